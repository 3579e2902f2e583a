"""Boundary selectors: strings that name the tensors a repair reads inside a host.

Grammar (the shapes cover what real hosts produce: mmdetection3d MVX-Net's ``img_neck`` tuple,
OpenPCDet Focals Conv-F's ``semseg`` dict and spconv ``(SparseConvTensor, batch_dict)`` stages,
MoME's ``pts_bbox_head.transformer`` inputs)::

    selector := module_path [":input"] subscript*
    subscript := "[" int ("," int)* "]" | "[" quoted-string "]"

* ``"img_neck"`` — the module's output; a tuple/list output means every tensor element is a level.
* ``"img_neck[0,2]"`` — chosen elements of a tuple/list output.
* ``"backbone_3d.semseg['layer1_feat2d']"`` — an entry of a dict output.
* ``"backbone_3d.conv3[0]"`` — the first element of a ``(features, extra)`` tuple.
* ``"pts_bbox_head.transformer:input[0]"`` — a positional input, read through a forward pre-hook.
* ``":input[0]['points']"`` — the empty path is the host itself (used to read raw points).

A *leaf* is a tensor or a sparse tensor (any object with ``.features`` and ``.replace_feature``, such as
spconv's ``SparseConvTensor`` or :class:`bfr.sparse.SparseTensor`).
"""
from __future__ import annotations

import ast
import dataclasses
import difflib
import re
from typing import Any, Sequence

import torch
from torch import nn

from bfr.sparse import is_sparse

_SUBSCRIPT = re.compile(r"\[([^\[\]]+)\]")


class SelectorError(ValueError):
    """A selector that does not parse or does not match the host."""


def is_leaf(x: Any) -> bool:
    return isinstance(x, torch.Tensor) or is_sparse(x)


@dataclasses.dataclass(frozen=True)
class Selector:
    """A parsed selector: module path, output or input, and the subscripts applied to that value."""

    text: str
    path: str
    on_input: bool
    keys: tuple[Any, ...]  # each: an int, a str, or a tuple of ints (several elements)

    @classmethod
    def parse(cls, text: str) -> "Selector":
        head, _, tail = text.partition("[")
        tail = "[" + tail if tail else ""
        path, sep, where = head.partition(":")
        if sep and where != "input":
            raise SelectorError(f"selector {text!r}: only ':input' may follow the module path, not {where!r}")
        keys: list[Any] = []
        pos = 0
        for m in _SUBSCRIPT.finditer(tail):
            if m.start() != pos:
                raise SelectorError(f"selector {text!r}: cannot parse {tail[pos:m.start()]!r}")
            pos = m.end()
            keys.append(_parse_key(text, m.group(1)))
        if pos != len(tail):
            raise SelectorError(f"selector {text!r}: cannot parse {tail[pos:]!r}")
        for k in keys[:-1]:
            if isinstance(k, tuple):
                raise SelectorError(f"selector {text!r}: a multi-element subscript must come last")
        return cls(text, path, bool(sep), tuple(keys))

    def module(self, host: nn.Module) -> nn.Module:
        """The host submodule this selector hooks; an unknown path lists the close valid names."""
        modules = dict(host.named_modules())
        if self.path not in modules:
            names = [n for n in modules if n]
            close = difflib.get_close_matches(self.path, names, n=8, cutoff=0.4)
            shown = close or names[:40]
            raise SelectorError(
                f"boundary {self.text!r}: the host ({type(host).__name__}) has no module {self.path!r}; "
                f"{'close' if close else 'valid'} names: {', '.join(shown)}"
                + ("" if close or len(names) <= 40 else f", ... ({len(names)} in all)")
            )
        return modules[self.path]

    # -- reading and writing leaves inside the hooked value -------------------------------------
    def leaves(self, value: Any) -> list[Any]:
        """The selected leaves, in order (every tensor element when the last value is a tuple/list)."""
        node = value
        for depth, key in enumerate(self.keys):
            if isinstance(key, tuple):
                return [self._leaf(_index(node, k, self, depth), depth) for k in key]
            node = _index(node, key, self, depth)
        if isinstance(node, (tuple, list)):
            found = [x for x in node if is_leaf(x)]
            if not found:
                raise SelectorError(f"boundary {self.text!r}: the selected {type(node).__name__} holds no tensor")
            return found
        return [self._leaf(node, len(self.keys))]

    def replace(self, value: Any, new: Sequence[Any]) -> Any:
        """``value`` with the selected leaves replaced by ``new`` (containers rebuilt, not mutated)."""
        return _replace(value, self.keys, list(new), self)

    def _leaf(self, node: Any, depth: int) -> Any:
        if not is_leaf(node):
            raise SelectorError(
                f"boundary {self.text!r}: selects a {type(node).__name__} after {depth} subscript(s), "
                "not a tensor or sparse tensor"
            )
        return node


def _parse_key(text: str, body: str) -> Any:
    try:
        key = ast.literal_eval(body if "," not in body or body.strip()[0] in "'\"" else f"({body},)")
    except (ValueError, SyntaxError):
        raise SelectorError(f"selector {text!r}: subscript [{body}] is neither integers nor a quoted key") from None
    if isinstance(key, tuple) and not all(isinstance(k, int) for k in key):
        raise SelectorError(f"selector {text!r}: subscript [{body}] mixes integers and keys")
    if not isinstance(key, (int, str, tuple)):
        raise SelectorError(f"selector {text!r}: subscript [{body}] is neither integers nor a quoted key")
    return key


def _index(node: Any, key: Any, sel: Selector, depth: int) -> Any:
    if isinstance(key, int):
        if not isinstance(node, (tuple, list)):
            raise SelectorError(
                f"boundary {sel.text!r}: subscript {depth} indexes a {type(node).__name__}, not a tuple or list"
            )
        if not -len(node) <= key < len(node):
            raise SelectorError(
                f"boundary {sel.text!r}: index {key} is out of range; valid indices are 0..{len(node) - 1}"
            )
        return node[key]
    if not isinstance(node, dict):
        raise SelectorError(f"boundary {sel.text!r}: key {key!r} indexes a {type(node).__name__}, not a dict")
    if key not in node:
        raise SelectorError(f"boundary {sel.text!r}: no key {key!r}; valid keys: {', '.join(map(repr, node))}")
    return node[key]


def _rebuild(node: Any, items: dict[Any, Any]) -> Any:
    """A copy of the container ``node`` with ``items`` (index or key -> value) swapped in."""
    if isinstance(node, dict):
        out = type(node)(node) if type(node) is not dict else dict(node)
        out.update(items)
        return out
    seq = list(node)
    for k, v in items.items():
        seq[k] = v
    if isinstance(node, tuple) and hasattr(node, "_fields"):  # namedtuple
        return type(node)(*seq)
    return type(node)(seq)


def _replace(node: Any, keys: tuple[Any, ...], new: list[Any], sel: Selector) -> Any:
    if not keys:
        if isinstance(node, (tuple, list)):
            it = iter(new)
            return _rebuild(node, {i: next(it) for i, x in enumerate(node) if is_leaf(x)})
        return new[0]
    key, rest = keys[0], keys[1:]
    if isinstance(key, tuple):
        return _rebuild(node, dict(zip(key, new)))
    return _rebuild(node, {key: _replace(_index(node, key, sel, 0), rest, new, sel)})

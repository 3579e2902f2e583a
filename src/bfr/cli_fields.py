"""Command-line flags derived from a config dataclass (as transformers' ``HfArgumentParser``).

A field is declared once, with its help in ``dataclasses.field(metadata={"help": ...})``; its flag
is the field name with dashes (``batch_size`` -> ``--batch-size``), its type the annotation's, its
default the field's, and ``--help`` prints that default. Booleans get ``--x`` / ``--no-x``. Metadata
``parse`` (a function of the flag's text), ``choices``, ``flag`` (another name) and ``aliases`` (more
option strings, e.g. an old spelling) refine a field; ``repeat`` makes a tuple field a repeatable flag
(``--repair A --repair B``); ``min`` / ``max`` (inclusive) and ``above`` (exclusive) bound a number,
or each number of a tuple.

:func:`check_fields` checks a config's values against the annotations and bounds of its fields (a
config calls it in ``__post_init__``, so values from flags, JSON files and code are checked alike);
the flags check the bounds when they are parsed.
"""
from __future__ import annotations

import argparse
import dataclasses
import functools
import json
import math
import shlex
import types
import typing
from typing import Any, Callable, ClassVar, Iterable, Protocol


def config_field(default: Any = dataclasses.MISSING, *, help: str, **metadata: Any) -> Any:
    """A dataclass field with its command-line ``help`` (and optional ``parse`` / ``choices`` /
    ``flag`` / ``aliases`` / ``format`` / ``repeat`` / ``min`` / ``max`` / ``above`` metadata);
    ``default_factory`` is passed through."""
    factory = metadata.pop("default_factory", dataclasses.MISSING)
    return dataclasses.field(default=default, default_factory=factory, metadata={"help": help, **metadata})


BOUNDS = ("min", "max", "above")


def check_bounds(value: Any, bounds: dict[str, Any], where: str) -> None:
    """Raise ``ValueError`` naming ``where`` when the number ``value`` breaks ``bounds`` (:data:`BOUNDS`)."""
    if "min" in bounds and value < bounds["min"]:
        raise ValueError(f"{where}: must be >= {bounds['min']}, got {value!r}")
    if "max" in bounds and value > bounds["max"]:
        raise ValueError(f"{where}: must be <= {bounds['max']}, got {value!r}")
    if "above" in bounds and not value > bounds["above"]:
        raise ValueError(f"{where}: must be > {bounds['above']}, got {value!r}")


_KIND_NAMES = {int: "an integer", float: "a number", str: "a string"}


def bounded(kind: Callable[[str], Any], **bounds: Any) -> Callable[[str], Any]:
    """An argparse ``type``: ``kind`` of the flag's text within ``bounds`` (``min``, ``max``, ``above``),
    so that ``--threads 0`` is refused when the command line is parsed."""
    def parse(text: str) -> Any:
        try:
            value = kind(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"expected {_KIND_NAMES.get(kind, kind.__name__)}, got {text!r}") from None
        if isinstance(value, (int, float)):
            try:
                check_bounds(value, bounds, "value")
            except ValueError as exc:
                raise argparse.ArgumentTypeError(str(exc).removeprefix("value: ")) from None
        return value

    parse.__name__ = getattr(kind, "__name__", "value")
    return parse


def _parse_or_argument_error(parse: Callable[[str], Any]) -> Callable[[str], Any]:
    """``parse`` with its ``ValueError`` shown as the flag's error message (argparse hides it otherwise)."""
    def wrapped(text: str) -> Any:
        try:
            return parse(text)
        except ValueError as exc:
            raise argparse.ArgumentTypeError(str(exc)) from None

    wrapped.__name__ = getattr(parse, "__name__", "value")
    return wrapped


@functools.lru_cache(maxsize=None)
def _hints(cls: type) -> dict[str, Any]:
    return typing.get_type_hints(cls)


class DataclassInstance(Protocol):
    """An instance of any dataclass (a command's or a model's config)."""

    __dataclass_fields__: ClassVar[dict[str, Any]]


def check_fields(config: DataclassInstance) -> None:
    """Check every field of the dataclass instance ``config`` against its annotation and bounds, and
    normalize it: ``int`` (an integral float such as JSON's ``64.0`` becomes an int; a bool or a string
    is refused), ``float`` (finite), ``str``, ``bool``, ``dict``, tuples and lists of those (a list
    becomes the annotated tuple), ``X | None``; other annotations (nested configs) check themselves.
    Raises ``ValueError`` naming ``Class.field`` and the value."""
    cls = type(config)
    hints = _hints(cls)
    for f in dataclasses.fields(config):
        value = getattr(config, f.name)
        bounds = {k: f.metadata[k] for k in BOUNDS if k in f.metadata}
        checked = _check_value(value, hints[f.name], bounds, f"{cls.__name__}.{f.name}")
        if checked is not value:
            object.__setattr__(config, f.name, checked)  # frozen dataclasses too


def _check_value(value: Any, annotation: Any, bounds: dict[str, Any], where: str) -> Any:
    origin, args = typing.get_origin(annotation), typing.get_args(annotation)
    if origin in (typing.Union, types.UnionType):
        if value is None and type(None) in args:
            return None
        options = [a for a in args if a is not type(None)]
        errors = []
        for option in options:
            try:
                return _check_value(value, option, bounds, where)
            except ValueError as exc:
                errors.append(exc)
        raise errors[0]
    if annotation is bool:
        if not isinstance(value, bool):
            raise ValueError(f"{where}: expected true or false, got {value!r}")
        return value
    if annotation is int:
        if isinstance(value, float) and value.is_integer():
            value = int(value)
        if isinstance(value, bool) or not isinstance(value, int):
            raise ValueError(f"{where}: expected an integer, got {value!r}")
        check_bounds(value, bounds, where)
        return value
    if annotation is float:
        if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value):
            raise ValueError(f"{where}: expected a finite number, got {value!r}")
        check_bounds(value, bounds, where)
        return value
    if annotation is str:
        if not isinstance(value, str):
            raise ValueError(f"{where}: expected a string, got {value!r}")
        return value
    if origin in (tuple, list):
        if isinstance(value, (str, bytes)) or not isinstance(value, (list, tuple)):
            raise ValueError(f"{where}: expected a list, got {value!r}")
        if origin is tuple and args and args[-1] is not Ellipsis:
            if len(value) != len(args):
                raise ValueError(f"{where}: expected {len(args)} values, got {value!r}")
            kinds = args
        else:
            kinds = (args[0] if args else Any,) * len(value)
        items = [_check_value(v, k, bounds, f"{where}[{i}]") for i, (v, k) in enumerate(zip(value, kinds))]
        return tuple(items) if origin is tuple else items
    if origin is dict or annotation is dict:
        if not isinstance(value, dict):
            raise ValueError(f"{where}: expected a JSON object, got {value!r}")
        return value
    return value


def parse_json_object(text: str) -> dict[str, Any]:
    """A JSON object given on the command line (an argparse ``type``)."""
    try:
        value = json.loads(text)
    except json.JSONDecodeError as e:
        raise argparse.ArgumentTypeError(f"invalid JSON ({e.msg} at column {e.colno})") from None
    if not isinstance(value, dict):
        raise argparse.ArgumentTypeError(f"expected a JSON object, got {text!r}")
    return value


def parse_names(text: str) -> tuple[str, ...]:
    """A comma-separated list of names (``"fog,snow"``) as a tuple; empty items are dropped."""
    return tuple(n for n in text.split(",") if n)


def field_flag(f: dataclasses.Field) -> str:
    """The flag of a field: ``metadata["flag"]`` or ``--`` + the name with dashes."""
    return f.metadata.get("flag", "--" + f.name.replace("_", "-"))


def field_default(f: dataclasses.Field) -> Any:
    """A dataclass field's default (its ``default_factory()`` called), or ``dataclasses.MISSING``."""
    if f.default is not dataclasses.MISSING:
        return f.default
    if f.default_factory is not dataclasses.MISSING:
        return f.default_factory()
    return dataclasses.MISSING


def _scalar_type(annotation: Any) -> Any:
    """int / float / str of ``X`` or ``X | None``; None for anything else."""
    args = [a for a in typing.get_args(annotation) if a is not type(None)]
    base = args[0] if len(args) == 1 else annotation
    return base if base in (int, float, str) else None


def add_config_arguments(parser: argparse.ArgumentParser, cls: type, skip: Iterable[str] = (),
                         defaults: dict[str, str] | None = None) -> None:
    """Add one flag per field of ``cls`` (except ``skip``); fields without a default are required.

    ``defaults`` replaces the printed default of a field (e.g. one computed at run time).
    """
    hints = typing.get_type_hints(cls)
    shown = defaults or {}
    for f in dataclasses.fields(cls):
        if f.name in skip:
            continue
        default = field_default(f)
        text = f.metadata.get("help", "")
        kw: dict[str, Any] = {"dest": f.name, "help": text}
        if "flag" in f.metadata:
            kw["metavar"] = f.metadata["flag"].lstrip("-").replace("-", "_").upper()
        flags = (field_flag(f), *f.metadata.get("aliases", ()))
        if hints[f.name] is bool:
            parser.add_argument(*flags, action=argparse.BooleanOptionalAction, default=default,
                                help=f"{text} (default: {'on' if default else 'off'})")
            continue
        bounds = {k: f.metadata[k] for k in BOUNDS if k in f.metadata}
        if f.metadata.get("repeat"):
            kw.update(action="append", type=str, metavar=f.name.upper())
        elif "parse" in f.metadata:
            kw["type"] = _parse_or_argument_error(f.metadata["parse"])
        elif _scalar_type(hints[f.name]) is not None:
            kw["type"] = bounded(_scalar_type(hints[f.name]), **bounds)
        else:
            raise TypeError(f"{cls.__name__}.{f.name}: no command-line type for {hints[f.name]}; give metadata 'parse'")
        if "choices" in f.metadata:
            kw["choices"] = f.metadata["choices"]
        if default is dataclasses.MISSING:
            kw["required"] = True
        else:
            kw["default"] = list(default) if f.metadata.get("repeat") else default  # append copies a list
            kw["help"] = f"{text} (default: {shown.get(f.name, _show(default))})"
        parser.add_argument(*flags, **kw)


def _show(value: Any) -> str:
    if isinstance(value, (tuple, list)):
        return ",".join(str(v) for v in value) or "none"
    return "none" if value is None else str(value)


def config_from_args(cls: type, args: argparse.Namespace, **changes: Any) -> Any:
    """``cls`` built from the parsed flags of its fields, with ``changes`` applied."""
    values = {f.name: getattr(args, f.name) for f in dataclasses.fields(cls) if hasattr(args, f.name)}
    return cls(**{**values, **changes})


def command_line(command: str, config: DataclassInstance, always: Iterable[str] = (), skip: Iterable[str] = ()) -> str:
    """``command`` with the flags that rebuild ``config``: the fields in ``always``, then every other
    field that differs from its default (booleans and ``metadata["format"]`` fields last), except ``skip``
    (fields that are no flag)."""
    always = list(always)
    fields = {f.name: f for f in dataclasses.fields(config) if f.name not in skip}
    values, switches = [], []
    for name in always + [n for n in fields if n not in always]:
        f, value = fields[name], getattr(config, name)
        if name not in always and value == field_default(f):
            continue
        if isinstance(value, bool):
            switches.append(field_flag(f) if value else "--no-" + field_flag(f)[2:])
        elif f.metadata.get("repeat"):
            values += [f"{field_flag(f)} {shlex.quote(str(v))}" for v in value]
        elif "format" in f.metadata:
            switches.append(f"{field_flag(f)} {shlex.quote(f.metadata['format'](value))}")
        else:
            values.append(f"{field_flag(f)} {shlex.quote(_show(value))}")
    return " ".join([command, *values, *switches])

"""One pass through a frozen host's prefix for every repaired copy of it.

A repair changes a host's computation only from its first boundary on: every module call that completes
before the first boundary fires has seen nothing the repair wrote, so its output is the same for the bare host
and for every repaired copy of it (same weights, same input, deterministic kernels). :func:`record_prefix` runs
the bare host once and keeps the outputs of those calls; :func:`replaying` runs a repaired copy with each of
them answered from the record, so only what follows its first boundary is computed. Calls are matched by
module name and call number, and each replayed call checks the shapes and dtypes of its inputs against the
recorded ones, so a host whose control flow differs (a data-dependent branch) raises :class:`PrefixMismatch`
instead of reading a wrong output.

Works on any ``nn.Module`` host; the boundaries come from the repairs' selectors (``bfr.host.selectors``).
"""
from __future__ import annotations

import collections
import contextlib
import dataclasses
import time
from typing import Any, Callable, Iterable, Iterator, Mapping

import torch
from torch import nn

from bfr.host.freeze import fingerprint
from bfr.host.selectors import Selector
from bfr.sparse import is_sparse


class PrefixMismatch(RuntimeError):
    """A replayed call's inputs differ from the recorded ones: the host's control flow changed."""


class _StopRecording(Exception):
    """Raised inside the recording pass once every model's first boundary has fired."""


@dataclasses.dataclass
class Call:
    """One completed module call of the recording pass."""

    name: str               #: module name in the host
    index: int              #: how many calls of that module came before it
    start: int              #: event number of its pre-hook
    end: int                #: event number of its hook (after it returned)
    parent: int | None      #: position in ``PrefixRecord.calls`` of the call it ran inside, None at the top
    signature: tuple        #: shapes and dtypes of its inputs
    output: Any = None
    nested: collections.Counter = dataclasses.field(default_factory=collections.Counter)  #: calls inside it


@dataclasses.dataclass
class PrefixRecord:
    """The calls of one recording pass, and for each boundary set the calls a replay answers."""

    calls: list[Call]
    cuts: dict[frozenset, int]   #: boundary set -> event number of its first boundary (calls ending by then)

    def reusable(self, boundaries: frozenset) -> dict[tuple[str, int], Call]:
        """``(name, index) -> call`` for the outermost calls that ended before the boundaries' first one."""
        cut = self.cuts.get(boundaries, -1)
        done = [c.end <= cut and c.output is not None for c in self.calls]
        return {(c.name, c.index): c for i, c in enumerate(self.calls)
                if done[i] and (c.parent is None or not done[c.parent])}


def boundary_set(model: Any) -> frozenset:
    """``{(module path, on_input)}`` of a repaired host's boundaries (empty for a bare host)."""
    return frozenset((s.path, s.on_input) for s in (Selector.parse(b.config.boundary)
                                                     for b in getattr(model, "branches", ())))


def _signature(args: tuple, kwargs: Mapping[str, Any]) -> tuple:
    """Shapes and dtypes of every tensor in a call's inputs (nested containers and sparse tensors included)."""
    out: list[Any] = []

    def walk(x: Any) -> None:
        if isinstance(x, torch.Tensor):
            out.append((tuple(x.shape), x.dtype))
        elif is_sparse(x):
            walk(x.features), walk(x.indices)
        elif isinstance(x, Mapping):
            for k in sorted(x, key=str):
                out.append(str(k))
                walk(x[k])
        elif isinstance(x, (list, tuple)):
            out.append(len(x))
            for v in x:
                walk(v)

    walk(args)
    walk(kwargs)
    return tuple(out)


def _copy(x: Any) -> Any:
    """A copy of a recorded output whose tensors a replaying host may modify in place."""
    if isinstance(x, torch.Tensor):
        return x.clone()
    if is_sparse(x):
        return x.replace_feature(x.features.clone())
    if isinstance(x, tuple) and hasattr(x, "_fields"):
        return type(x)(*(_copy(v) for v in x))
    if isinstance(x, (list, tuple)):
        return type(x)(_copy(v) for v in x)
    if isinstance(x, dict):
        return {k: _copy(v) for k, v in x.items()}
    return x


def record_prefix(host: nn.Module, run: Callable[[], Any], boundary_sets: Iterable[frozenset],
                  need_result: bool = True) -> tuple[Any, PrefixRecord]:
    """Run ``run()`` (a call of the bare ``host``) and record its module calls up to the last first boundary
    of ``boundary_sets``. Returns ``(run's result, record)``; with ``need_result=False`` the pass stops as soon
    as every set's first boundary has fired and the result is None."""
    # a set that reads the host's own input ('' is the host) ends the prefix before anything ran
    sets = [s for s in set(boundary_sets) if s and all(path for path, _ in s)]
    cut_at = collections.defaultdict(list)  # (module name, on_input) -> the sets it may end
    for s in sets:
        for b in s:
            cut_at[b].append(s)
    record = PrefixRecord([], {})
    stack: list[int] = []
    counts: collections.Counter = collections.Counter()
    event = 0

    def cut(key: tuple[str, bool]) -> None:
        for s in cut_at.get(key, ()):
            record.cuts.setdefault(s, event)
        if not need_result and sets and len(record.cuts) == len(sets):
            raise _StopRecording

    def pre(name: str) -> Callable:
        def hook(module: nn.Module, args: tuple, kwargs: dict) -> None:
            nonlocal event
            event += 1
            cut((name, True))
            call = Call(name, counts[name], event, -1, stack[-1] if stack else None, _signature(args, kwargs))
            counts[name] += 1
            for i in stack:
                record.calls[i].nested[name] += 1
            stack.append(len(record.calls))
            record.calls.append(call)
        return hook

    def post(name: str) -> Callable:
        def hook(module: nn.Module, args: tuple, kwargs: dict, output: Any) -> None:
            nonlocal event
            event += 1
            call = record.calls[stack.pop()]
            call.end = event
            if len(record.cuts) < len(sets):  # some model still reuses what ends now
                call.output = output
            cut((name, False))
        return hook

    handles = []
    for name, module in host.named_modules():
        if name:  # the host itself is the caller, never replayed
            handles.append(module.register_forward_pre_hook(pre(name), with_kwargs=True))
            handles.append(module.register_forward_hook(post(name), with_kwargs=True))
    try:
        with torch.no_grad():
            result = run()
    except _StopRecording:
        result = None
    finally:
        for h in handles:
            h.remove()
    keep = {id(c) for s in sets for c in record.reusable(s).values()}
    for c in record.calls:
        if id(c) not in keep:
            c.output = None
    return result, record


@contextlib.contextmanager
def replaying(host: nn.Module, calls: Mapping[tuple[str, int], Call]) -> Iterator[None]:
    """While active, the ``index``-th call of module ``name`` of ``host`` returns a copy of the recorded
    output of ``calls[(name, index)]`` without running, after checking its inputs against the record."""
    counts: collections.Counter = collections.Counter()
    modules = dict(host.named_modules())
    patched: list[tuple[nn.Module, Any]] = []
    handles = []
    entered: set[str] = set()  # modules called through __call__ (the record counts only those calls)

    def replace(name: str, module: nn.Module) -> None:
        original = module.forward

        def forward(*args: Any, **kwargs: Any) -> Any:
            if name not in entered:  # a direct .forward() call: never recorded, never replayed
                return original(*args, **kwargs)
            entered.discard(name)
            index = counts[name]
            counts[name] += 1
            call = calls.get((name, index))
            if call is None:
                return original(*args, **kwargs)
            if _signature(args, kwargs) != call.signature:
                raise PrefixMismatch(f"{name} (call {index}): its inputs differ from the recorded pass "
                                     "(the host's control flow depends on something the record does not hold)")
            counts.update(call.nested)  # the calls it would have made inside
            return _copy(call.output)

        patched.append((module, module.__dict__.get("forward")))
        module.forward = forward
        handles.append(module.register_forward_pre_hook(lambda *_: entered.add(name)))

    for name in {n for n, _ in calls}:
        replace(name, modules[name])
    try:
        yield
    finally:
        for h in handles:
            h.remove()
        for module, before in reversed(patched):
            if before is None:
                del module.forward
            else:
                module.forward = before


def _is_repaired(model: Any) -> bool:
    """A repaired host (``bfr.RepairedHost``): its frozen ``host`` and its repair ``branches``."""
    return isinstance(getattr(model, "host", None), nn.Module) and hasattr(model, "branches")


def _bare(model: Any) -> nn.Module | None:
    """The frozen host under ``model``: ``model.host`` for a repaired host, the model itself for a bare
    ``nn.Module`` host, None for anything else (e.g. a test-time adapter, whose weights change as it runs)."""
    if _is_repaired(model):
        return model.host
    return model if isinstance(model, nn.Module) else None


class SharedPrefix:
    """Several models of the same frozen host (bare copies and repaired copies with its fingerprint), called
    together on one batch: the host's input is prepared once, its prefix runs once, and each repaired copy
    computes only what follows its first boundary (:func:`record_prefix`, :func:`replaying`). Other models
    are called as they are. ``call`` returns exactly what calling each model on its own returns."""

    def __init__(self, models: Mapping[str, Any]) -> None:
        self.models = dict(models)
        by_host: dict[str, list[str]] = {}
        for name, model in self.models.items():
            host = _bare(model)
            if host is not None:
                by_host.setdefault(fingerprint(host), []).append(name)
        self.groups: list[list[str]] = [names for names in by_host.values() if len(names) > 1]
        self.alone = [n for n in self.models if not any(n in g for g in self.groups)]

    def call(self, method: str, prepare: Callable[[Any], Any],
             seconds: dict[str, float] | None = None) -> dict[str, Any]:
        """``{name: getattr(model, method)(prepare(model))}`` for every model. ``prepare(model)`` makes its
        input (e.g. ``lambda m: m.preprocess(frames)``); within a group it runs once, for the first model.
        ``seconds``, when given, gains each model's wall time: its own part, the group's input and
        prefix counted for the group's first model."""
        clock = _Clock(seconds)
        out = {}
        for n in self.alone:
            with clock(n):
                out[n] = getattr(self.models[n], method)(prepare(self.models[n]))
        for names in self.groups:
            with clock(names[0]):
                batch = prepare(self.models[names[0]])
            out.update(self._call_group(names, method, batch, clock))
        return {n: out[n] for n in self.models}

    def _call_group(self, names: list[str], method: str, batch: Any, clock: "_Clock") -> dict[str, Any]:
        repaired = [n for n in names if _is_repaired(self.models[n])]
        bare = [n for n in names if n not in repaired]
        sets = {n: boundary_set(self.models[n]) for n in repaired}
        recorder = self.models[bare[0]] if bare else self.models[repaired[0]].host
        with clock(names[0]):
            result, record = record_prefix(recorder, lambda: getattr(recorder, method)(batch), sets.values(),
                                           need_result=bool(bare))
        out = {bare[0]: result} if bare else {}
        for n in bare[1:]:
            with clock(n):
                out[n] = getattr(self.models[n], method)(batch)
        for n in repaired:
            model = self.models[n]
            with clock(n):
                try:
                    with replaying(model.host, record.reusable(sets[n])):
                        out[n] = getattr(model, method)(batch)
                except PrefixMismatch:
                    out[n] = getattr(model, method)(batch)
        return out


class _Clock:
    """``with clock(name):`` adds the block's wall time to ``seconds[name]`` (nothing when ``seconds`` is None)."""

    def __init__(self, seconds: dict[str, float] | None) -> None:
        self.seconds = seconds

    @contextlib.contextmanager
    def __call__(self, name: str) -> Iterator[None]:
        t0 = time.perf_counter()
        try:
            yield
        finally:
            if self.seconds is not None:
                self.seconds[name] = self.seconds.get(name, 0.0) + time.perf_counter() - t0

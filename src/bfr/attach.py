"""Attach / detach / save / load: the PEFT-like entry points of BFR.

``repaired = bfr.attach(host, config)`` freezes ``host`` and installs the repair modules at the named
boundaries with forward (pre-)hooks, so no host code is edited and ``repaired(...)`` (or any host
method that calls its submodules, such as ``repaired.loss(batch)``) runs the repaired detector.
Because every repair scale starts at zero, the repaired detector equals the host bit for bit until
it is trained (paper §3.4); :meth:`RepairedHost.verify_identity` certifies it.
"""
from __future__ import annotations

import contextlib
import copy
import dataclasses
import hashlib
import json
import logging
import os
import warnings
from pathlib import Path
from typing import Any, Callable, Iterator

import numpy as np
import torch
from torch import nn

from bfr import __version__
from bfr.config import CameraRepairConfig, LidarRepairConfig, RepairConfig
from bfr.data._io import WeightsMismatchError, atomic_write_bytes, atomic_write_text, check_fits, state_dict_bytes
from bfr.host.freeze import fingerprint, freeze, set_host_mode, tensor_signature
from bfr.host.selectors import Selector, SelectorError
from bfr.repair.camera import CameraRepair
from bfr.sparse import is_sparse
from bfr.zoo import model_folder

log = logging.getLogger(__name__)

WEIGHTS_FILE = "repair.safetensors"
CONFIG_FILE = "repair.json"
FORMAT = "bfr-repair/1"


class IdentityError(AssertionError):
    """The repaired detector's outputs are not bitwise equal to the host's."""


class NondeterministicHostError(RuntimeError):
    """The host gives two different outputs for the same input, so no identity can be certified."""

    FIX = "run it with torch.set_num_threads(1) and torch.use_deterministic_algorithms(True)"


class RepairCheckpointError(ValueError):
    """A repair directory that is missing, damaged, or made for another host."""


@dataclasses.dataclass
class IdentityReport:
    """Result of :meth:`RepairedHost.verify_identity`."""

    tensors: int
    elements: int
    mismatches: list[str]

    @property
    def ok(self) -> bool:
        return not self.mismatches and self.tensors > 0

    def __str__(self) -> str:
        if self.ok:
            return (f"identity certificate: {self.tensors} output tensor(s), {self.elements:,} elements, "
                    "bitwise equal to the host (torch.equal)")
        if not self.tensors:
            return "identity check FAILED: the host output holds no tensor to compare"
        return "identity check FAILED: " + "; ".join(self.mismatches[:5]) + (
            f" (+{len(self.mismatches) - 5} more)" if len(self.mismatches) > 5 else "")


def compare_outputs(ref: Any, out: Any, where: str = "output") -> IdentityReport:
    """Bitwise comparison of two nested outputs: tensors and numpy arrays anywhere in dicts, lists, tuples,
    dataclasses and plain objects (a host's ``predict`` returns numpy annos; a host may carry its input
    objects, such as calibrations, into its output). Objects without an ``__eq__`` of their own are compared
    field by field (``__dict__`` / ``__slots__``), since two copies of them are never ``==``."""
    report = IdentityReport(0, 0, [])
    _compare(ref, out, where, report)
    return report


def _fields(obj: Any) -> dict[str, Any] | None:
    """An object's attributes (``__dict__`` and ``__slots__``), or None when it has neither."""
    fields = dict(vars(obj)) if hasattr(obj, "__dict__") else {}
    for cls in type(obj).__mro__:
        for name in getattr(cls, "__slots__", ()):
            if hasattr(obj, name) and name not in ("__dict__", "__weakref__"):
                fields[name] = getattr(obj, name)
    return fields if fields or hasattr(obj, "__dict__") else None


def _compare(a: Any, b: Any, where: str, rep: IdentityReport, depth: int = 0) -> None:
    if isinstance(a, torch.Tensor):
        if not isinstance(b, torch.Tensor):
            rep.mismatches.append(f"{where}: tensor vs {type(b).__name__}")
            return
        rep.tensors += 1
        rep.elements += a.numel()
        if a.shape != b.shape or a.dtype != b.dtype:
            rep.mismatches.append(f"{where}: {tuple(a.shape)}/{a.dtype} vs {tuple(b.shape)}/{b.dtype}")
        elif not torch.equal(a, b):
            diff = (a.double() - b.double()).abs().nan_to_num(float("inf")).max().item() if a.numel() else 0
            rep.mismatches.append(f"{where}: values differ (max |diff| {diff:.3g})")
    elif isinstance(a, np.ndarray):
        if not isinstance(b, np.ndarray):
            rep.mismatches.append(f"{where}: array vs {type(b).__name__}")
            return
        rep.tensors += 1
        rep.elements += a.size
        if a.shape != b.shape or a.dtype != b.dtype:
            rep.mismatches.append(f"{where}: {a.shape}/{a.dtype} vs {b.shape}/{b.dtype}")
        elif a.tobytes() != b.tobytes():  # bitwise, as torch.equal (NaN == NaN when the bits agree)
            rep.mismatches.append(f"{where}: array values differ")
    elif is_sparse(a):
        _compare(a.features, getattr(b, "features", None), f"{where}.features", rep)
        _compare(a.indices, getattr(b, "indices", None), f"{where}.indices", rep)
    elif isinstance(a, dict):
        if not isinstance(b, dict) or set(a) != set(b):
            rep.mismatches.append(f"{where}: dict keys differ")
            return
        for k in a:
            _compare(a[k], b[k], f"{where}[{k!r}]", rep, depth + 1)
    elif isinstance(a, (list, tuple)):
        if not isinstance(b, (list, tuple)) or len(a) != len(b):
            rep.mismatches.append(f"{where}: sequence lengths differ")
            return
        for i, (x, y) in enumerate(zip(a, b)):
            _compare(x, y, f"{where}[{i}]", rep, depth + 1)
    elif dataclasses.is_dataclass(a) and not isinstance(a, type):
        for f in dataclasses.fields(a):
            _compare(getattr(a, f.name), getattr(b, f.name, None), f"{where}.{f.name}", rep, depth + 1)
    elif (type(a).__eq__ is object.__eq__ and type(b) is type(a) and depth < _MAX_DEPTH
          and (fields := _fields(a)) is not None):
        other = _fields(b) or {}
        if set(fields) != set(other):
            rep.mismatches.append(f"{where}: {type(a).__name__} attributes differ")
            return
        for k in fields:
            _compare(fields[k], other[k], f"{where}.{k}", rep, depth + 1)
    else:
        try:
            equal = bool(a == b) if not hasattr(a, "shape") else bool((a == b).all())
        except Exception:  # noqa: BLE001 - anything incomparable counts as different
            equal = False
        if not equal:
            rep.mismatches.append(f"{where}: {type(a).__name__} values differ")


#: Nesting depth up to which plain objects are compared field by field (deeper ones by ``==``), which
#: also ends a walk through objects that refer to each other.
_MAX_DEPTH = 32


@dataclasses.dataclass(frozen=True)
class Branch:
    """One installed repair: its ``name`` (its key in ``RepairedHost.repairs`` and the prefix of its
    saved weights), its module and the config it was built from."""

    name: str
    module: nn.Module
    config: CameraRepairConfig | LidarRepairConfig

    @property
    def lr(self) -> float:
        """The branch's learning rate (its config's)."""
        return self.config.lr


class RepairedHost(nn.Module):
    """A frozen host with BFR repairs installed at its boundaries (build it with :func:`attach`).

    Attributes:
        host: the wrapped detector (frozen; its parameters never receive gradients).
        config: the :class:`~bfr.config.RepairConfig`.
        repairs: ``nn.ModuleDict`` of the repair modules: ``"camera"`` and ``"lidar_0"``, ``"lidar_1"``, ...
        branches: the same repairs as :class:`Branch` objects (name, module, config), camera first,
            then the LiDAR repairs in ``config.lidar`` order; address a repair through these.
    """

    def __init__(self, host: nn.Module, config: RepairConfig) -> None:
        super().__init__()
        self.host = host
        self.config = config
        self.repairs = nn.ModuleDict()
        self.branches: list[Branch] = []
        self._modes_before = {n: m.training for n, m in host.named_modules()}
        self._requires_grad_before = freeze(host)
        self._handles: list[Any] = []
        self._enabled = True
        self._points: list[torch.Tensor] | None = None
        try:
            self._install()
        except Exception:
            self._remove_hooks()
            self._restore_host()
            raise
        self.train(host.training)

    # -- installation ---------------------------------------------------------------------------
    def _install(self) -> None:
        cam = self.config.camera
        if cam is not None:
            camera = self._add_branch("camera", CameraRepair.from_config(cam), cam)
            self._hook(Selector.parse(cam.boundary), self._camera_fn(camera))
        points_selectors = {c.points for c in self.config.lidar if c.points}
        if len(points_selectors) > 1:
            raise SelectorError(f"all LiDAR repairs must read the same points, got {sorted(points_selectors)}")
        if points_selectors:
            self._hook(Selector.parse(points_selectors.pop()), self._capture_points, observe=True)
        for i, lcfg in enumerate(self.config.lidar):
            from bfr.repair.lidar import build_lidar_repair  # BFR-L; imported only when used

            lidar = self._add_branch(f"lidar_{i}", build_lidar_repair(lcfg), lcfg)
            self._hook(Selector.parse(lcfg.boundary), self._lidar_fn(lidar, lcfg.points is not None))

    def _add_branch(self, name: str, module: nn.Module, config: CameraRepairConfig | LidarRepairConfig) -> nn.Module:
        self.repairs[name] = module
        self.branches.append(Branch(name, module, config))
        return module

    @property
    def camera_branch(self) -> Branch | None:
        """The BFR-C branch, or None."""
        return next((b for b in self.branches if isinstance(b.config, CameraRepairConfig)), None)

    @property
    def lidar_branches(self) -> list[Branch]:
        """The BFR-L branches, in ``config.lidar`` order."""
        return [b for b in self.branches if isinstance(b.config, LidarRepairConfig)]

    def _hook(self, sel: Selector, fn: Callable[[Selector, list[Any]], list[Any]], observe: bool = False) -> None:
        """Install ``fn`` (selected leaves -> new leaves) at ``sel``; ``observe`` hooks return nothing."""
        module = sel.module(self.host)
        if sel.on_input:
            def pre_hook(_m: nn.Module, args: tuple, kwargs: dict) -> Any:
                if not self._enabled:
                    return None
                new = fn(sel, sel.leaves(args))
                return None if observe else (sel.replace(args, new), kwargs)

            self._handles.append(module.register_forward_pre_hook(pre_hook, with_kwargs=True))
        else:
            def hook(_m: nn.Module, _args: tuple, output: Any) -> Any:
                if not self._enabled:
                    return None
                new = fn(sel, sel.leaves(output))
                return None if observe else sel.replace(output, new)

            self._handles.append(module.register_forward_hook(hook))

    def _camera_fn(self, camera: nn.Module) -> Callable[[Selector, list[Any]], list[Any]]:
        def fn(sel: Selector, leaves: list[Any]) -> list[Any]:
            if any(is_sparse(x) for x in leaves):
                raise SelectorError(f"camera boundary {sel.text!r} selects a sparse tensor; BFR-C needs dense levels")
            return camera(leaves)

        return fn

    def _capture_points(self, sel: Selector, leaves: list[Any]) -> list[Any]:
        self._points = leaves
        return leaves

    def _lidar_fn(self, lidar: nn.Module, needs_points: bool) -> Callable[[Selector, list[Any]], list[Any]]:
        def fn(sel: Selector, leaves: list[Any]) -> list[Any]:
            if len(leaves) != 1:
                raise SelectorError(f"LiDAR boundary {sel.text!r} must select one tensor, it selects {len(leaves)}")
            if needs_points and self._points is None:
                raise SelectorError(
                    f"LiDAR boundary {sel.text!r} needs raw points, but its points selector had not run yet")
            return [lidar(leaves[0], points=self._points)]

        return fn

    # -- running ----------------------------------------------------------------------------------
    def forward(self, *args: Any, **kwargs: Any) -> Any:
        """The host's own call signature, with the repairs active."""
        return self.host(*args, **kwargs)

    def __getattr__(self, name: str) -> Any:
        try:
            return super().__getattr__(name)
        except AttributeError:
            if name == "host":
                raise
            return getattr(self.host, name)  # host methods (loss, predict, ...) run with the repairs

    def train(self, mode: bool = True) -> "RepairedHost":
        """Repairs follow ``mode``; host norms with running statistics and dropout stay in eval."""
        self.training = mode
        set_host_mode(self.host, mode)
        self.repairs.train(mode)
        return self

    @contextlib.contextmanager
    def disabled(self) -> Iterator[nn.Module]:
        """``with repaired.disabled(): ...`` runs the bare host."""
        before, self._enabled = self._enabled, False
        try:
            yield self.host
        finally:
            self._enabled = before

    def trainable_parameters(self) -> list[nn.Parameter]:
        """The repair parameters (the only ones an optimizer may see)."""
        return [p for p in self.repairs.parameters() if p.requires_grad]

    def parameter_counts(self) -> tuple[int, int]:
        """(trainable, all) parameter counts, host included in ``all``."""
        trainable = sum(p.numel() for p in self.trainable_parameters())
        total = trainable + sum(p.numel() for p in self.host.parameters())
        return trainable, total

    def print_trainable_parameters(self) -> str:
        """Print (and return) ``trainable params: X || all params: Y || trainable%: Z``."""
        t, n = self.parameter_counts()
        line = f"trainable params: {t:,d} || all params: {n:,d} || trainable%: {100 * t / max(n, 1):.4f}"
        print(line)
        return line

    def verify_identity(self, *inputs: Any, method: str | None = None, **kwargs: Any) -> IdentityReport:
        """Run host and repaired on copies of the same inputs; require bitwise-equal outputs.

        ``method`` names a host method to compare instead of ``forward`` (e.g. ``"predict"``).
        Raises :class:`IdentityError` on any difference; returns the report otherwise. Before blaming the
        repair for a difference it runs the bare host a second time: a host that differs from itself
        (multi-threaded CPU kernels, atomics on a GPU) raises :class:`NondeterministicHostError` instead.
        """
        call = getattr(self.host, method) if method else self.host

        def run(repaired: bool) -> Any:
            with torch.no_grad():
                if repaired:
                    return call(*copy.deepcopy(inputs), **copy.deepcopy(kwargs))
                with self.disabled():
                    return call(*copy.deepcopy(inputs), **copy.deepcopy(kwargs))

        was = self.training
        self.train(False)
        try:
            ref, out = run(False), run(True)
            report = compare_outputs(ref, out)
            if not report.ok and report.tensors:
                again = compare_outputs(ref, run(False), where="host output")
                if not again.ok:
                    raise NondeterministicHostError(
                        f"the host itself gives different outputs for the same input "
                        f"({again.mismatches[0]}), so the identity cannot be certified: "
                        f"{NondeterministicHostError.FIX}")
        finally:
            self.train(was)
        if not report.ok:
            raise IdentityError(str(report))
        return report

    # -- detaching and saving ---------------------------------------------------------------------
    def _remove_hooks(self) -> None:
        for h in self._handles:
            h.remove()
        self._handles.clear()

    def _restore_host(self) -> None:
        for n, p in self.host.named_parameters():
            p.requires_grad_(self._requires_grad_before.get(n, p.requires_grad))
        for n, m in self.host.named_modules():
            m.training = self._modes_before.get(n, m.training)

    def detach(self) -> nn.Module:
        """Remove every hook, restore the host's flags and modes, and return the bare host."""
        self._remove_hooks()
        self._restore_host()
        return self.host

    def save_repair(self, directory: str | os.PathLike) -> Path:
        """Write ``repair.safetensors`` (repair weights only) and ``repair.json`` atomically."""
        out = Path(directory)
        data = state_dict_bytes(self.repairs, metadata={"format": FORMAT})
        meta = {
            "format": FORMAT,
            "bfr_version": __version__,
            "variant": self.config.variant,
            "config": self.config.to_dict(),
            "boundaries": {b.name: b.config.boundary for b in self.branches},
            "host": {
                "class": f"{type(self.host).__module__}.{type(self.host).__qualname__}",
                "fingerprint": fingerprint(self.host),
                "tensors": tensor_signature(self.host),
            },
            "weights": {
                "file": WEIGHTS_FILE,
                "bytes": len(data),
                "sha256": hashlib.sha256(data).hexdigest(),
                "tensors": {k: list(v.shape) for k, v in self.repairs.state_dict().items()},
            },
            "trainable_params": self.parameter_counts()[0],
        }
        atomic_write_bytes(out / WEIGHTS_FILE, data)
        atomic_write_text(out / CONFIG_FILE, json.dumps(meta, indent=2, sort_keys=True))
        # debug: a checkpoint writes into a temporary folder first and names the final one itself
        log.debug("saved %s repair (%d params) to %s", self.config.variant, meta["trainable_params"], out)
        return out


def attach(host: nn.Module, config: RepairConfig, check_identity: Any = None) -> RepairedHost:
    """Freeze ``host`` and install the repair described by ``config``.

    Args:
        host: a trained PyTorch detector (any ``nn.Module``).
        config: which boundaries to repair and how.
        check_identity: optional example inputs (a tuple of positional arguments, or one argument);
            when given, :meth:`RepairedHost.verify_identity` runs on them before returning.
    """
    repaired = RepairedHost(host, config)
    if check_identity is not None:
        args = check_identity if isinstance(check_identity, tuple) else (check_identity,)
        log.info("%s", repaired.verify_identity(*args))
    return repaired


def _describe_host_difference(stored: dict[str, Any], host: nn.Module) -> str:
    cls = f"{type(host).__module__}.{type(host).__qualname__}"
    parts = []
    if stored.get("class") != cls:
        parts.append(f"host class {cls} differs from the trained host's {stored.get('class')}")
    theirs, ours = stored.get("tensors", {}), tensor_signature(host)
    missing = sorted(set(theirs) - set(ours))
    extra = sorted(set(ours) - set(theirs))
    reshaped = sorted(k for k in set(theirs) & set(ours) if theirs[k] != ours[k])
    if missing:
        parts.append(f"{len(missing)} tensor(s) missing, e.g. {', '.join(missing[:3])}")
    if extra:
        parts.append(f"{len(extra)} unexpected tensor(s), e.g. {', '.join(extra[:3])}")
    if reshaped:
        k = reshaped[0]
        parts.append(f"{len(reshaped)} tensor(s) with other shapes, e.g. {k}: {ours[k]} vs {theirs[k]}")
    if not parts:
        parts.append("same architecture (names and shapes) but different weight values")
    return "; ".join(parts)


def load_repair(host: nn.Module, directory: str | os.PathLike, strict: bool = True) -> RepairedHost:
    """Rebuild the repair saved in ``directory`` on ``host`` and load its weights. ``directory`` is a repair
    folder or the name of a shipped repair (``"pointfusion-cl"``; ``bfr models`` lists them,
    :func:`bfr.zoo.model_folder`).

    Refuses (``RepairCheckpointError``) a missing or damaged file, weights with NaN / inf values and
    a host whose fingerprint differs from the one the repair was trained on (``strict=False`` only
    warns about the host).
    """
    from safetensors import SafetensorError
    from safetensors.torch import load_file

    d = model_folder(directory, "repair")
    meta_path, weights_path = d / CONFIG_FILE, d / WEIGHTS_FILE
    if not meta_path.is_file():
        raise RepairCheckpointError(f"{meta_path}: missing (not a BFR repair directory)")
    try:
        meta = json.loads(meta_path.read_text())
        config = RepairConfig.from_dict(meta["config"])
        host_meta, weights_meta = meta["host"], meta["weights"]
    except (json.JSONDecodeError, KeyError, TypeError) as e:
        raise RepairCheckpointError(f"{meta_path}: not a valid BFR repair config ({e!r})") from None
    except ValueError as e:  # a config field of another type or out of range, named by the config
        raise RepairCheckpointError(f"{meta_path}: {e}") from None
    if meta.get("format") != FORMAT:
        raise RepairCheckpointError(f"{meta_path}: format {meta.get('format')!r}, expected {FORMAT!r}")
    found = fingerprint(host)
    if found != host_meta.get("fingerprint"):
        msg = (f"{meta_path}: this repair was trained on another host "
               f"({_describe_host_difference(host_meta, host)}); fingerprint {found[:12]} != "
               f"{str(host_meta.get('fingerprint'))[:12]}")
        if strict:
            raise RepairCheckpointError(msg + "; use it with the host it was trained on, or train a repair "
                                        "for this host (bfr repair --host ...)")
        warnings.warn(msg, stacklevel=2)
    if not weights_path.is_file():
        raise RepairCheckpointError(f"{weights_path}: missing")
    data = weights_path.read_bytes()
    if len(data) != weights_meta.get("bytes"):
        raise RepairCheckpointError(
            f"{weights_path}: truncated or altered: {len(data)} bytes, expected {weights_meta.get('bytes')}")
    if hashlib.sha256(data).hexdigest() != weights_meta.get("sha256"):
        raise RepairCheckpointError(f"{weights_path}: checksum does not match {meta_path}")
    try:
        state = load_file(str(weights_path))
    except (SafetensorError, OSError) as e:
        raise RepairCheckpointError(f"{weights_path}: cannot be read as safetensors ({e})") from None
    bad = sorted(k for k, v in state.items() if v.is_floating_point() and not bool(torch.isfinite(v).all()))
    if bad:
        raise RepairCheckpointError(f"{weights_path}: {len(bad)} tensor(s) hold NaN or inf values, e.g. "
                                    f"{', '.join(bad[:3])} (a diverged training run?)")
    def skeleton() -> dict[str, torch.Tensor]:  # built on the meta device: the shapes, nothing allocated
        built = RepairedHost(host, config)
        state = built.repairs.state_dict()
        built.detach()
        return state

    try:
        check_fits(skeleton, weights_path, meta_path)
    except WeightsMismatchError as e:
        raise RepairCheckpointError(str(e)) from None
    repaired = RepairedHost(host, config)
    try:
        repaired.repairs.load_state_dict(state, strict=True)
    except RuntimeError as e:
        repaired.detach()
        raise RepairCheckpointError(f"{weights_path}: weights do not fit the configured repair ({e})") from None
    return repaired

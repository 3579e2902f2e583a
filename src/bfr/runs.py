"""Run folders: the epoch checkpoints a training run (host or repair) writes, and how to read them back.

A run folder holds complete epoch folders and an atomic pointer to the newest one::

    OUT/epoch_003/<model files>, optimizer.safetensors, state.json
    OUT/latest.json      {"epoch": 3, "dir": "epoch_003"}

An epoch folder is written under a temporary name and renamed into place, and only then is
``latest.json`` replaced, so a run killed at any moment resumes from its last complete epoch.
"""
from __future__ import annotations

import dataclasses
import json
import os
import shutil
from pathlib import Path
from typing import Any, Callable

import torch
from safetensors.torch import load as load_safetensors, save as save_safetensors

from bfr.data._io import atomic_write_bytes, atomic_write_text

LATEST = "latest.json"
OPTIMIZER = "optimizer.safetensors"
STATE = "state.json"


def optimizer_tensors(opt: torch.optim.Optimizer) -> tuple[dict[str, torch.Tensor], dict[str, Any]]:
    """Optimizer state as flat safetensors-ready tensors ``"<param index>.<name>"`` + JSON-able groups."""
    sd = opt.state_dict()
    tensors = {f"{i}.{k}": torch.as_tensor(v).detach().clone().contiguous()
               for i, st in sd["state"].items() for k, v in st.items()}
    return tensors, {"param_groups": sd["param_groups"]}


def load_optimizer(opt: torch.optim.Optimizer, tensors: dict[str, torch.Tensor], meta: dict[str, Any]) -> None:
    """Inverse of :func:`optimizer_tensors`."""
    state: dict[int, dict[str, torch.Tensor]] = {}
    for key, value in tensors.items():
        i, name = key.split(".", 1)
        state.setdefault(int(i), {})[name] = value
    opt.load_state_dict({"state": state, "param_groups": meta["param_groups"]})


def latest_checkpoint(out: str | os.PathLike) -> Path | None:
    """The newest complete epoch folder of a run, or None."""
    pointer = Path(out) / LATEST
    if not pointer.is_file():
        return None
    return Path(out) / json.loads(pointer.read_text())["dir"]


def resolve_repair_dir(path: str | os.PathLike) -> Path:
    """A repair folder (``repair.json``), or a repair training run's folder (its latest epoch)."""
    from bfr.attach import CONFIG_FILE, RepairCheckpointError

    p = Path(path)
    if (p / CONFIG_FILE).is_file():
        return p
    latest = latest_checkpoint(p)
    if latest is None:
        raise RepairCheckpointError(f"{p}: neither a repair folder ({CONFIG_FILE}) nor a training run ({LATEST})")
    return latest


def check_resumable(folder: Path, key: str, config: Any, may_change: set[str]) -> None:
    """Refuse to resume from ``folder`` when its ``state.json[key]`` differs from the dataclass ``config``
    in any field outside ``may_change`` (where the run writes, how long it runs, how many cores)."""
    saved = json.loads((folder / STATE).read_text())[key]
    diff = {k: (saved.get(k), v) for k, v in dataclasses.asdict(config).items()
            if k not in may_change and saved.get(k) != (list(v) if isinstance(v, tuple) else v)}
    if diff:
        raise ValueError(f"{folder}/{STATE}: cannot resume, the run's config differs "
                         f"(saved, now): {diff}; use another --out or start over")


def read_checkpoint(folder: Path, opt: torch.optim.Optimizer) -> dict[str, Any]:
    """Load the optimizer state of an epoch folder into ``opt``; returns its ``state.json``."""
    state = json.loads((folder / STATE).read_text())
    load_optimizer(opt, load_safetensors((folder / OPTIMIZER).read_bytes()), state)
    return state


def save_checkpoint(out: Path, state: dict[str, Any], write_model: Callable[[Path], Any],
                    opt: torch.optim.Optimizer, keep: int = 2) -> Path:
    """Write ``epoch_XXX/`` (``write_model(folder)``, optimizer, ``state``), then point ``latest.json`` at it.

    ``state["epoch"]`` names the folder; only the ``keep`` newest epoch folders are kept.
    """
    name = f"epoch_{state['epoch']:03d}"
    tmp = out / f".{name}.tmp"
    if tmp.exists():
        shutil.rmtree(tmp)
    tmp.mkdir(parents=True)
    write_model(tmp)
    tensors, groups = optimizer_tensors(opt)
    atomic_write_bytes(tmp / OPTIMIZER, save_safetensors(tensors))
    atomic_write_text(tmp / STATE, json.dumps({**state, **groups}, indent=2, sort_keys=True) + "\n")
    final = out / name
    if final.exists():
        shutil.rmtree(final)
    os.replace(tmp, final)
    atomic_write_text(out / LATEST, json.dumps({"epoch": state["epoch"], "dir": name}) + "\n")
    for old in sorted(out.glob("epoch_*"))[:-keep]:
        shutil.rmtree(old)
    return final

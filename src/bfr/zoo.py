"""The models shipped inside the package, by name: ``bfr/assets/hosts/<name>`` and ``bfr/assets/repairs/<name>``.

    host = bfr.load_host("pointfusion")                # a shipped host, by name (or any host folder)
    repaired = bfr.load_repair(host, "pointfusion-cl")  # a shipped repair of it (or any repair folder)
    bfr.model_folder("pointfusion-cl")                 # the folder a name stands for

:func:`model_folder` is the one lookup: the loaders (``bfr.load_host``, ``bfr.models.checkpoint.read_host_meta``,
``bfr.load_repair``, ``bfr.runs.resolve_host_dir`` / ``resolve_repair_dir``) pass what they are given through it,
so every command flag that takes a host checkpoint folder (``--host``, ``--baseline NAME=HOST_DIR``) or a repair
(``--repair [NAME=]DIR``) takes a shipped model's name as well. ``bfr models`` lists the shipped models with
the reference numbers their own JSON files record. This module reads JSON only (no torch).
"""
from __future__ import annotations

import argparse
import json
import os
import shlex
import sys
from importlib import resources
from pathlib import Path
from typing import Any

from bfr.data._io import SAFE_NAME, atomic_write_text, read_json

#: Kind of model -> (its folder under ``bfr/assets``, the file that makes a folder a model of that kind).
KINDS = {"host": ("hosts", "host.json"), "repair": ("repairs", "repair.json")}


def assets_root() -> Path:
    """The package's ``assets`` folder (it may be missing from a build without the shipped checkpoints)."""
    return Path(str(resources.files("bfr") / "assets"))


def shipped_models(kind: str | None = None) -> dict[str, Path]:
    """Name -> folder of every shipped model of ``kind`` (``"host"``, ``"repair"``; None: hosts, then repairs),
    each kind sorted by name: the folders under ``assets/hosts`` holding a ``host.json`` and under
    ``assets/repairs`` holding a ``repair.json``."""
    models: dict[str, Path] = {}
    for k in _kinds(kind):
        folder, config = KINDS[k]
        root = assets_root() / folder
        if root.is_dir():
            models.update((p.name, p) for p in sorted(root.iterdir()) if (p / config).is_file())
    return models


def model_folder(name_or_path: str | os.PathLike, kind: str | None = None) -> Path:
    """The folder ``name_or_path`` stands for: the path itself when it exists (a path wins), otherwise the
    shipped model of that name (of ``kind``: ``"host"``, ``"repair"``; None: either).

    A name that is neither (no path separator, not starting with a dot) raises a one-line ``ValueError``
    listing the shipped names; a path that does not exist comes back unchanged, for the loader to report."""
    path = Path(name_or_path)
    if path.exists():
        return path
    text = os.fspath(name_or_path)
    wanted = shipped_models(kind)
    if text in wanted:
        return wanted[text]
    if not SAFE_NAME.fullmatch(text):
        return path
    what = kind or "model"
    listing = "; ".join(f"shipped {k}s: {', '.join(shipped_models(k)) or 'none in this build'}" for k in _kinds(kind))
    other = next((k for k in KINDS if k != kind and text in shipped_models(k)), None)
    if kind is not None and other is not None:
        raise ValueError(f"{text!r} is a shipped {other}, not a {kind} ({listing})")
    raise ValueError(f"{text!r}: no such folder and no shipped {what} of that name ({listing}; `bfr models` "
                     "lists them)")


def _kinds(kind: str | None) -> list[str]:
    if kind is not None and kind not in KINDS:
        raise ValueError(f"unknown kind of model {kind!r}; valid: {', '.join(KINDS)}")
    return [kind] if kind else list(KINDS)


# --- what the shipped models record --------------------------------------------------------------


def describe(name: str, folder: Path, kind: str) -> dict[str, Any]:
    """What a shipped model's own JSON files record about it: for a host its model, classes, the
    validation metrics of its shipped epoch (``host.json``) and ``reference.json``; for a repair its host,
    variant, trained parameters and the training losses of its shipped epoch (``repair.json``,
    ``provenance.json``)."""
    record: dict[str, Any] = {"name": name, "kind": kind, "folder": str(folder)}
    if kind == "host":
        meta = read_json(folder / "host.json", "host config")
        config = meta.get("config", {})
        record.update(model=config.get("model"), classes=config.get("classes"), camera=config.get("use_camera"),
                      epoch=meta.get("epoch"))
        entry = _epoch_entry(meta)
        if isinstance(entry, dict) and isinstance(entry.get("val"), dict):
            command = _flags(meta.get("command"))
            frames = command.get("--val-frames")
            record["validation"] = {"split": command.get("--val-split"),
                                    "frames": int(frames) if frames and frames.isdigit() else frames,
                                    "metrics": entry["val"]}
        if (folder / "reference.json").is_file():
            record["reference"] = read_json(folder / "reference.json", "host reference")
        return record
    meta = read_json(folder / "repair.json", "repair config")
    record.update(variant=meta.get("variant"), trainable_params=meta.get("trainable_params"),
                  boundaries=meta.get("boundaries"), host=None)
    if (folder / "provenance.json").is_file():
        provenance = read_json(folder / "provenance.json", "repair provenance")
        if isinstance(provenance.get("host"), str):
            record["host"] = Path(provenance["host"]).name  # "hosts/<name>"
        record["epoch"] = provenance.get("epoch")
        entry = _epoch_entry(provenance)
        if isinstance(entry, dict):
            record["training"] = {k: v for k, v in entry.items() if k == "det" or k.startswith("det/")}
    return record


def _epoch_entry(meta: dict[str, Any]) -> Any:
    """The ``history`` entry of the checkpoint's own ``epoch`` (the last entry when none matches)."""
    history = meta.get("history") or [None]
    return next((h for h in history if isinstance(h, dict) and h.get("epoch") == meta.get("epoch")), history[-1])


def _flags(command: Any) -> dict[str, str]:
    """``--flag value`` pairs of a recorded command line."""
    words = shlex.split(command) if isinstance(command, str) else []
    return {w: v for w, v in zip(words, words[1:]) if w.startswith("--") and not v.startswith("--")}


def _headline(metrics: dict[str, Any], classes: list[str]) -> tuple[str, list[float]]:
    """(label, values) of the numbers ``bfr eval-host`` prints: nuScenes mAP / NDS, else each class's
    moderate 3D / BEV AP_R40."""
    if "mean_ap" in metrics and "nd_score" in metrics:
        return "mAP / NDS", [100 * metrics["mean_ap"], 100 * metrics["nd_score"]]
    shown = [c for c in classes if f"{c}_3d/moderate_R40" in metrics and f"{c}_bev/moderate_R40" in metrics]
    label = ", ".join(f"{c} 3D / BEV" for c in shown) + " AP_R40 moderate"
    return label, [metrics[f"{c}_{k}/moderate_R40"] for c in shown for k in ("3d", "bev")]


def _numbers(values: list[float]) -> str:
    return " / ".join(f"{v:.2f}" for v in values)


def reference_numbers(record: dict[str, Any]) -> str:
    """The headline numbers of a :func:`describe` record, each with the file and frames it comes from."""
    if record["kind"] == "repair":
        parts = []
        if record.get("trainable_params") is not None:
            parts.append(f"{record['trainable_params']:,d} trained parameters (repair.json)")
        training = record.get("training") or {}
        if "det" in training:
            parts.append(f"training det loss {training['det']:.4f} (provenance.json: epoch {record.get('epoch')})")
        return "; ".join(parts)
    classes = list(record.get("classes") or [])
    label, parts = None, []
    if "validation" in record:
        v = record["validation"]
        label, values = _headline(v["metrics"], classes)
        source = "; ".join(x for x in (v["frames"] and f"{v['frames']} frames", f"epoch {record.get('epoch')}") if x)
        parts.append(f"{v['split'] or 'validation'} {_numbers(values)} (host.json: {source})")
    ref = record.get("reference")
    runs = [(k, m) for k, m in ref.items() if isinstance(m, dict) and m] if isinstance(ref, dict) else []
    if runs:
        label = label or _headline(runs[0][1], classes)[0]
        shown = ", ".join(f"{k} {_numbers(_headline(m, classes)[1])}" for k, m in runs)
        source = f"{ref['frames']} frames of {ref.get('data')}" if ref.get("frames") else str(ref.get("data"))
        parts.append(f"{ref.get('split') or 'reference'} {shown} (reference.json: {source})")
    return f"{label}: {'; '.join(parts)}" if parts else ""


def models_table(records: list[dict[str, Any]]) -> str:
    """The Markdown table ``bfr models`` prints: name, kind, host and variant (of a repair), reference numbers."""
    lines = ["| name | kind | host | variant | reference numbers (the model's own JSON files) |",
             "|---|---|---|---|---|"]
    for r in records:
        host, variant = (r.get("host") or "?", r.get("variant") or "?") if r["kind"] == "repair" else ("", "")
        lines.append(f"| {r['name']} | {r['kind']} | {host} | {variant} | {reference_numbers(r)} |")
    return "\n".join(lines)


# --- CLI ------------------------------------------------------------------------------------------


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "models", help="list the shipped hosts and repairs (names that --host and --repair take)",
        description="List every host and repair shipped with the package (bfr/assets): its name, which every "
        "--host / --repair / --baseline flag and bfr.load_host / bfr.load_repair take in place of a folder, its "
        "kind (for a repair its host and variant) and the reference numbers its own JSON files record.")
    p.add_argument("--json", default=None, metavar="FILE",
                   help="also write every record (all numbers the JSON files hold) to FILE as JSON; '-' prints "
                   "the JSON instead of the table (default: the table only)")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    """``bfr models``."""
    records = [describe(name, folder, kind) for kind in KINDS for name, folder in shipped_models(kind).items()]
    if args.json == "-":
        json.dump(records, sys.stdout, indent=2)
        print()
        return 0
    print(models_table(records) if records else f"no shipped models under {assets_root()} in this build")
    if args.json:
        atomic_write_text(args.json, json.dumps(records, indent=2) + "\n")
    return 0

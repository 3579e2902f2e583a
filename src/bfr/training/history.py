"""The per-epoch record of a training run as a table: ``bfr history RUN``.

Every training command (``bfr train-host``, ``bfr repair``, ``bfr finetune``) keeps one history record per
epoch (:mod:`bfr.training.loop`): wall seconds, CPU seconds, the epoch means of the logged loss terms and, for a
host trained with ``--val-frames``, the metrics of its validation frames. The record travels in the epoch's
``state.json`` and, for a shipped host, in ``host.json``; a repair's ``provenance.json`` holds it too. This
module finds it from a run folder, an epoch folder or a shipped model's name and writes the curve a host's
README shows. It reads JSON only (no torch).
"""
from __future__ import annotations

import argparse
import json
import math
import shlex
from pathlib import Path
from typing import Any

from bfr.data._io import atomic_write_text, read_json
from bfr.zoo import model_folder

#: Validation metric of a record -> (column label after the split name, factor to the printed number). KITTI
#: hosts record Car AP_R40 in percent, nuScenes hosts mAP / NDS as fractions and their loss.
VAL_COLUMNS = {
    "Car_3d/moderate_R40": ("3D moderate", 1.0),
    "Car_bev/moderate_R40": ("BEV moderate", 1.0),
    "loss": ("loss", 1.0),
    "mean_ap": ("mAP", 100.0),
    "nd_score": ("NDS", 100.0),
}
#: Files that may carry a run's history, in the order they are read.
HISTORY_FILES = ("state.json", "host.json", "provenance.json")


def find_history(path: str | Path) -> tuple[list[dict[str, Any]], dict[str, Any], Path]:
    """(history records, the whole JSON record that holds them, the file read) of a training folder (its
    newest epoch, ``latest.json``), an epoch folder or a shipped model (name or folder).

    Raises ``ValueError`` naming the folder when none of ``HISTORY_FILES`` there holds a history."""
    folder = model_folder(path)
    if not folder.is_dir():
        raise ValueError(f"{folder}: no such folder (a training run, an epoch folder or a shipped model's name)")
    latest = folder / "latest.json"
    if latest.is_file():
        pointer = read_json(latest)
        if not isinstance(pointer, dict) or not isinstance(pointer.get("dir"), str):
            raise ValueError(f"{latest}: expected an object with the newest epoch folder under 'dir'")
        folder = folder / pointer["dir"]
    for name in HISTORY_FILES:
        file = folder / name
        if file.is_file():
            record = read_json(file)
            history = record.get("history") if isinstance(record, dict) else None
            if isinstance(history, list) and history and all(isinstance(r, dict) for r in history):
                return history, record, file
    raise ValueError(f"{folder}: no training history in {', '.join(HISTORY_FILES)}")


def curve(history: list[dict[str, Any]], split: str = "dev") -> tuple[list[str], list[list[str]]]:
    """(header, rows) of the per-epoch table: epoch, wall and CPU seconds, peak resident memory of the training
    process, train loss and the validation metrics present in any record (``VAL_COLUMNS``, labelled with
    ``split``); a missing value prints as -."""
    vals = [r.get("val") if isinstance(r.get("val"), dict) else {} for r in history]
    val_keys = [k for k in VAL_COLUMNS if any(k in v for v in vals)]
    # a host run logs its total loss; a repair run its detection loss ("det") beside its own terms
    loss_key = "loss" if any("loss" in r for r in history) else "det"
    header = ["epoch", "wall s", "CPU s", "peak RSS MiB", "train loss" if loss_key == "loss" else "train det loss"]
    header += [f"{split} {VAL_COLUMNS[k][0]}" for k in val_keys]
    rows = []
    for r, val in zip(history, vals):
        cells = [str(r.get("epoch", "-")), _number(r.get("seconds"), 0), _number(r.get("cpu_seconds"), 0),
                 _number(r.get("peak_rss_mb"), 0), _number(r.get(loss_key), 3)]
        cells += [_number(val.get(k), 3 if k == "loss" else 2, VAL_COLUMNS[k][1]) for k in val_keys]
        rows.append(cells)
    return header, rows


def _number(value: Any, decimals: int, factor: float = 1.0) -> str:
    if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value):
        return "-"
    return f"{value * factor:.{decimals}f}"


def markdown(header: list[str], rows: list[list[str]]) -> str:
    """A Markdown table."""
    lines = ["| " + " | ".join(header) + " |", "|" + "---|" * len(header)]
    return "\n".join(lines + ["| " + " | ".join(r) + " |" for r in rows]) + "\n"


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "history", help="print the per-epoch record of a training run (wall / CPU seconds, memory, loss, dev metrics)",
        description="Print the per-epoch history of a training run as a Markdown table: a `bfr train-host`, "
        "`bfr repair` or `bfr finetune` output folder (its newest epoch), one epoch folder, or a shipped model's "
        "name. Columns: epoch, wall and CPU seconds, peak resident memory, train loss, and the validation metrics a "
        "host run recorded.")
    p.add_argument("run", help="training output folder, epoch folder, or shipped model name")
    p.add_argument("--json", default=None, metavar="FILE",
                   help="also write the table as JSON (header, rows, source) to FILE, '-' for stdout only "
                   "(default: none)")
    p.set_defaults(func=run)


def validation_split(record: dict[str, Any]) -> str:
    """The split a run validated on: its training config's ``val_split``, else the ``--val-split`` of its
    recorded command, else ``HostTrainConfig``'s default (``val``)."""
    config = record.get("train_config")
    if isinstance(config, dict) and config.get("val_split"):
        return str(config["val_split"])
    words = shlex.split(str(record.get("command") or ""))
    for i, word in enumerate(words):
        if word.startswith("--val-split="):
            return word.split("=", 1)[1]
        if word == "--val-split" and i + 1 < len(words):
            return words[i + 1]
    return "val"


def run(args: argparse.Namespace) -> int:
    history, record, source = find_history(args.run)
    header, rows = curve(history, validation_split(record))
    table = json.dumps({"header": header, "rows": rows, "source": str(source)}, indent=2)
    if args.json == "-":
        print(table)
        return 0
    print(f"{source} ({len(rows)} epochs)\n")
    print(markdown(header, rows), end="")
    if args.json:
        atomic_write_text(args.json, table)
    return 0

"""Where a report's numbers come from: the ``bfr`` version, the report's and an equivalent ``bfr grid``
command, the host, repairs and baselines with their fingerprints and weights checksums, the data, the
seeds (:func:`provenance`)."""
from __future__ import annotations

import dataclasses
import hashlib
import json
import shlex
from pathlib import Path
from typing import Any

import bfr
from bfr.bench.figures import qualitative_caption
from bfr.bench.layout import TENT
from bfr.bench.load import Run
from bfr.cli_fields import command_line


#: ``bfr grid`` flags the report's command always writes, changed from the default or not.
GRID_COMMAND_FIELDS = ("host", "data", "suite", "severities", "out", "split", "seed", "classes")


def grid_command(config: dict[str, Any]) -> str:
    """A ``bfr grid`` command line that reproduces the run's configuration (``RUN/grid.json``'s ``config``):
    the :class:`~bfr.bench.grid.GridConfig` flags (:func:`bfr.cli_fields.command_line`), then one
    ``--repair`` / ``--baseline`` / ``--tent`` per scored model and one ``--tent-with`` for the repairs
    adapted by Tent."""
    # bfr.bench.grid imports torch, which `import bfr.bench.report` does without; only this row needs it
    from bfr.bench.grid import KITTI_CLASSES, GridConfig

    args, tent_with = [], []
    for m in config["models"]:
        tent = m.get("tent_lr") is not None
        if m.get("repair") and tent:  # NAME+Tent: a listed repair adapted by Tent
            tent_with.append(m["name"].removesuffix(f"+{TENT}"))
        elif m.get("repair"):
            args += ["--repair", f"{m['name']}={m['repair']}"]
        if m.get("host"):
            args += ["--baseline", f"{m['name']}={m['host']}"]
        if tent and not m.get("repair"):
            args += ["--tent", "--tent-lr", str(m["tent_lr"])]
    if tent_with:
        args += ["--tent-with", ",".join(tent_with)]
    cfg, always = GridConfig.from_dict(config), GRID_COMMAND_FIELDS
    if not cfg.classes:  # a nuScenes grid's "classes with ground truth": what leaving out --classes gives
        cfg, always = dataclasses.replace(cfg, classes=KITTI_CLASSES), tuple(f for f in always if f != "classes")
    flags = command_line("bfr grid", cfg, always=always, skip=("models",))
    return " ".join([flags, *map(shlex.quote, args)])


def _baseline_provenance(path: str) -> str:
    """Where a baseline host checkpoint came from: its folder, weights checksum and, for a fine-tuned
    host, the host it was fine-tuned from."""
    # these import torch, which `import bfr.bench.report` does without
    from bfr.models.checkpoint import WEIGHTS, read_host_meta
    from bfr.runs import resolve_host_dir

    try:
        folder = resolve_host_dir(path)
        source = read_host_meta(folder).get("finetuned_from")
        made = f"; fine-tuned from {source['host']} ({source['fingerprint'][:12]})" if source else ""
        return f"{folder}; weights sha256 {_sha256(folder / WEIGHTS)}{made}"
    except Exception as err:
        return f"{path} (not readable: {type(err).__name__}: {err})"


def _sha256(path: Path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as fh:
        for block in iter(lambda: fh.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


def provenance(run: Run, bootstrap: int, seed: int, command: str | None,
               qualitative: tuple[str, str, int] | None) -> list[tuple[str, str]]:
    """(what, value) rows: versions, the host and repairs with fingerprints, data, seeds, commands."""
    cfg = run.config
    rows = [("bfr version", bfr.__version__)]
    if command:
        rows.append(("report command", command))
    if all(k in cfg for k in ("host", "data", "suite", "severities", "out", "split", "seed", "classes")):
        rows.append(("grid command (equivalent)", grid_command(cfg)))
        rows.append(("host", cfg["host"]))
        try:  # these import torch, which `import bfr.bench.report` does without
            from bfr.host.freeze import fingerprint
            from bfr.models.checkpoint import load_host

            host_fp = fingerprint(load_host(cfg["host"]))
        except Exception as err:  # the report is still worth writing when the host moved
            host_fp = f"not computed ({type(err).__name__}: {err})"
        rows.append(("host fingerprint", host_fp))
        from bfr.runs import resolve_repair_dir  # imports torch, as above

        for m in cfg["models"]:
            if not m.get("repair"):
                continue
            try:
                folder = resolve_repair_dir(m["repair"])
                meta = json.loads((folder / "repair.json").read_text())
                trained_on = meta.get("host", {}).get("fingerprint", "?")
                same = "the host above" if trained_on == host_fp else f"host {trained_on}"
                value = f"{folder}; weights sha256 {_sha256(folder / 'repair.safetensors')}; trained on {same}"
            except Exception as err:
                value = f"{m['repair']} (not readable: {type(err).__name__}: {err})"
            rows.append((f"repair {m['name']}", value))
        for m in cfg["models"]:
            if m.get("host"):
                rows.append((f"baseline {m['name']}", _baseline_provenance(m["host"])))
        ids = next(iter(run.cells.values()))["frame_ids"] if run.cells else []
        span = f" ({ids[0]} .. {ids[-1]})" if ids else ""
        rows += [("data", f"{cfg['data']}, split {cfg['split']}, {len(ids)} frames{span}"),
                 ("corruptions", f"suite {cfg['suite']}, {len(run.corruptions())} corruptions, severities "
                                 f"{', '.join(map(str, run.severities()))}; corruption seed {cfg['seed']}")]
    rows.append(("bootstrap", f"{bootstrap} frame resamples, seed {seed}, 95% percentile intervals"))
    if qualitative:
        model, selection, qseed = qualitative
        rows.append(("bird's-eye figure", f"{model}; {qualitative_caption(selection, qseed)}"))
    return rows

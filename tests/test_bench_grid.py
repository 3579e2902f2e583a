"""The grid runner and the report on the real fixture frames with a tiny host."""
from __future__ import annotations

import dataclasses
import json

import numpy as np
import pytest

from bfr.bench.grid import GridConfig, model_specs, parse_shard, run_grid
from bfr.bench.layout import CLEAN, cell_dir
from bfr.bench.load import Run
from bfr.bench.report import write_report
from bfr.bench.stats import summary
from bfr.bench.tables import render_table, table_rows

from _world import fixture_dataset, identity_and_perturbed_repairs

NAMES = ["fog", "gaussian_c"]


@pytest.fixture(scope="module")
def world(tmp_path_factory, kitti_fixture_root):
    root = tmp_path_factory.mktemp("grid")
    data = fixture_dataset(kitti_fixture_root, root / "data")
    host_dir = identity_and_perturbed_repairs(root)
    return root, data, host_dir


def grid_config(world, out, **kw) -> GridConfig:
    root, data, host_dir = world
    specs = model_specs([f"ident={root / 'identity'}", f"moved={root / 'perturbed'}"])
    base = dict(host=str(host_dir), models=specs, data=str(data), severities=(1, 2), out=str(out),
                corruptions=NAMES, batch_size=2)
    return GridConfig(**{**base, **kw})


def read(path):
    return json.loads(path.read_text())


def without_timing(record: dict) -> dict:
    """A cell record without its wall-clock field (everything else is deterministic)."""
    return {k: v for k, v in record.items() if k != "seconds"}


def test_grid_pairs_models_resumes_and_shards(world, tmp_path):
    cfg = grid_config(world, tmp_path / "run")
    run_grid(cfg, progress=False)
    cells = cfg.cells()
    assert cells[0] == (CLEAN, 0) and len(cells) == 1 + 2 * 2
    for corruption, severity in cells:
        folder = cell_dir(cfg.out, corruption, severity)
        host, ident, moved = (read(folder / f"{m}.json") for m in ("host", "ident", "moved"))
        # An untrained repair is an exact identity of the host through the whole pipeline.
        assert ident["detections"] == host["detections"] and ident["metrics"] == host["metrics"]
        assert host["frame_ids"] == ["000000", "000008"]
    moved = read(cell_dir(cfg.out, "fog", 2) / "moved.json")
    host = read(cell_dir(cfg.out, "fog", 2) / "host.json")
    assert moved["detections"] != host["detections"]
    assert set(moved["diagnostics"]) >= {"camera_amplitude", "lidar_0_weights", "lidar_0_rho"}
    assert moved["diagnostics"]["camera_amplitude"][0] > 0
    # The corrupted inputs really differ from the clean ones (the host sees other points).
    clean = read(cell_dir(cfg.out, CLEAN, 0) / "host.json")
    assert clean["detections"] != host["detections"]

    # Resume: a removed cell is recomputed byte for byte; finished cells are not touched.
    target = cell_dir(cfg.out, "gaussian_c", 1) / "moved.json"
    before = without_timing(read(target))
    untouched = cell_dir(cfg.out, "fog", 1) / "host.json"
    stamp = untouched.stat().st_mtime_ns
    target.unlink()
    run_grid(cfg, progress=False)
    assert without_timing(read(target)) == before and untouched.stat().st_mtime_ns == stamp

    # Shards split the cells disjointly and give the same files as one process.
    sharded = grid_config(world, tmp_path / "sharded")
    for i in range(2):
        run_grid(sharded, shard=(i, 2), progress=False)
    for corruption, severity in cells:
        for m in ("host", "moved"):
            a = read(cell_dir(cfg.out, corruption, severity) / f"{m}.json")
            b = read(cell_dir(sharded.out, corruption, severity) / f"{m}.json")
            assert without_timing(a) == without_timing(b)

    with pytest.raises(ValueError, match="another configuration"):
        run_grid(grid_config(world, tmp_path / "run", seed=7), progress=False)
    with pytest.raises(ValueError, match="not in suite"):
        grid_config(world, tmp_path / "x", corruptions=["nope"]).cells()
    assert parse_shard("1/3") == (1, 3)
    with pytest.raises(ValueError):
        parse_shard("3/3")

    # The report: identity repair has delta exactly 0 with a [0, 0] interval; all files are written.
    out = write_report(cfg.out, bootstrap=20)
    report = read(out / "report.json")
    assert report["deltas"]["ident"]["ap_cor"] == [0.0, 0.0, 0.0]
    assert report["deltas"]["ident"]["clean"] == [0.0, 0.0, 0.0]
    for name in ("table.md", "table.tex", "table.csv", "deltas.md", "index.html",
                 "figures/delta_ap.png", "figures/ap_vs_severity.png", "figures/diagnostics.png",
                 "figures/qualitative_bev.png"):
        assert (out / name).is_file(), name
    page = (out / "index.html").read_text()
    assert "figures/delta_ap.png" in page and "Average (AP_cor)" in page


def test_grid_cells_hold_what_each_model_predicts_alone(world, tmp_path):
    """The grid scores its models through one shared prefix per batch; every model's stored detections
    are what that model predicts on its own, frame batch by frame batch."""
    import torch

    import bfr
    from bfr.data.kitti import KittiDataset
    from bfr.models.checkpoint import load_host

    root, data, host_dir = world
    cfg = grid_config(world, tmp_path / "run", corruptions=["gaussian_c"], severities=(1,))
    run_grid(cfg, progress=False)
    frames = [KittiDataset(data, split="val")[i] for i in range(2)]
    alone = {"host": load_host(host_dir).eval(),
             "moved": bfr.load_repair(load_host(host_dir), root / "perturbed").eval()}
    stored = {m: read(cell_dir(cfg.out, CLEAN, 0) / f"{m}.json")["detections"] for m in alone}
    for m, model in alone.items():
        with torch.no_grad():
            preds = model.predict(model.preprocess(frames))
        assert len(stored[m]) == len(preds) == 2
        for got, want in zip(stored[m], preds):
            np.testing.assert_array_equal(np.asarray(got["score"]), want["score"])
            np.testing.assert_array_equal(np.asarray(got["location"]), want["location"])
    assert stored["moved"] != stored["host"]


def test_table_numbers_and_marks_from_known_cells(tmp_path):
    """AP_cor, RCE and the best / second-best marks on a hand-made run with known APs."""
    ap = {"host": {CLEAN: 80.0, "fog": (40.0, 20.0), "snow": (60.0, 50.0)},
          "A": {CLEAN: 79.0, "fog": (50.0, 30.0), "snow": (61.0, 49.0)},
          "B": {CLEAN: 81.0, "fog": (45.0, 25.0), "snow": (70.0, 60.0)}}
    cells = [[CLEAN, 0]] + [[c, s] for c in ("fog", "snow") for s in (1, 2)]
    spec = {"config": {"models": [{"name": m, "repair": None} for m in ap], "suite": "kitti-c"}, "cells": cells}
    (tmp_path / "grid.json").write_text(json.dumps(spec))
    for m, values in ap.items():
        for c, s in cells:
            v = values[c] if c == CLEAN else values[c][s - 1]
            folder = cell_dir(tmp_path, c, s)
            folder.mkdir(parents=True, exist_ok=True)
            (folder / f"{m}.json").write_text(json.dumps({"metrics": {"Car_3d/moderate_R40": v},
                                                          "frame_ids": ["0"], "detections": []}))
    run = Run.load(tmp_path)
    stats = summary(run)
    # Host: AP_cor = mean(40, 20, 60, 50) = 42.5; RCE = 100 (1 - 42.5 / 80) = 46.875.
    assert stats["host"]["ap_cor"] == pytest.approx(42.5)
    assert stats["host"]["rce"] == pytest.approx(46.875)
    assert stats["B"]["per_corruption"]["snow"] == pytest.approx(65.0)
    md = render_table(run, table_rows(run, stats), "markdown")
    fog = next(line for line in md.splitlines() if "| Fog |" in line)
    assert fog.split("|")[3:6] == [" 30.00 ", " **40.00** ", " *35.00* "]  # Markdown has no underline
    rce_row = next(line for line in md.splitlines() if "RCE" in line)
    assert "**" in rce_row.split("|")[5]  # B has the lowest RCE: best is the smallest there
    tex = render_table(run, table_rows(run, stats), "latex")
    assert "\\textbf{40.00}" in tex and "Weather" in tex
    csv = render_table(run, table_rows(run, stats), "csv").splitlines()
    assert csv[0] == "Group,Corruption,host,A,B" and np.isclose(float(csv[1].split(",")[2]), 80.0)


def test_holdout_scores_only_the_frames_repair_training_left_out(world, kitti_fixture_root):
    from bfr.bench.grid import frames_of
    from bfr.data.kitti import KittiDataset

    train = KittiDataset(kitti_fixture_root, split="val").frame_ids
    cfg = grid_config(world, "unused", split="val", data=str(kitti_fixture_root))
    ids = lambda c: [f.frame_id for f in frames_of(c, CLEAN, 0)]  # noqa: E731
    assert ids(cfg) == list(train)
    assert ids(dataclasses.replace(cfg, holdout=1)) == list(train[-1:])
    assert ids(dataclasses.replace(cfg, holdout=1, max_frames=5)) == list(train[-1:])

"""Grid cells carry the fingerprints they were computed from: a replaced repair is recomputed, a
changed host or setting is refused naming the keys, shards with other seeds cannot mix, a run folder
grows with new models / corruptions / severities, names from files cannot leave the run folder."""
from __future__ import annotations

import json
import shutil

import pytest

from bfr.bench.grid import CLEAN, GridConfig, cell_dir, model_specs, run_grid
from bfr.bench.report import Run
from bfr.cli import main

import test_bench_grid
from _world import tiny_host

#: The fixture of test_bench_grid.py: data, tiny host, identity + perturbed repairs.
world = test_bench_grid.world


def config(world, out, repairs=None, **kw) -> GridConfig:
    root, data, host_dir = world
    repairs = repairs if repairs is not None else [f"BFR={root / 'identity'}"]
    base = dict(host=str(host_dir), models=model_specs(repairs), data=str(data), severities=(1,), out=str(out),
                corruptions=["gaussian_c"], batch_size=2)
    return GridConfig(**{**base, **kw})


def read(path):
    return json.loads(path.read_text())


def stamps(out) -> dict[str, int]:
    return {str(p.relative_to(out)): p.stat().st_mtime_ns for p in (out / "cells").rglob("*.json")}


def test_cells_record_their_inputs_and_a_replaced_repair_is_recomputed(world, tmp_path):
    root = world[0]
    repair = tmp_path / "repair"
    shutil.copytree(root / "identity", repair)
    cfg = config(world, tmp_path / "run", repairs=[f"BFR={repair}"])
    run_grid(cfg, progress=False)
    cell = cell_dir(cfg.out, "gaussian_c", 1)
    record = read(cell / "BFR.json")
    assert set(record["inputs"]) == {"host", "repair", "seed", "data"} and record["inputs"]["seed"] == 0
    assert read(cell / "host.json")["inputs"]["repair"] is None
    assert record["detections"] == read(cell / "host.json")["detections"]  # the identity repair
    host_stamp = (cell / "host.json").stat().st_mtime_ns

    shutil.rmtree(repair)
    shutil.copytree(root / "perturbed", repair)  # another repair behind the same folder
    run_grid(cfg, progress=False)
    assert read(cell / "BFR.json")["inputs"]["repair"] != record["inputs"]["repair"]
    assert read(cell / "BFR.json")["detections"] != read(cell / "host.json")["detections"]
    assert (cell / "host.json").stat().st_mtime_ns == host_stamp  # the host's cells are reused


def test_shards_with_another_seed_are_refused(world, tmp_path):
    out = tmp_path / "run"
    run_grid(config(world, out, seed=5), shard=(1, 2), progress=False)
    with pytest.raises(ValueError, match=r"another configuration \(seed 5 -> 0\)"):
        run_grid(config(world, out, seed=0), shard=(0, 2), progress=False)


def test_a_changed_host_or_setting_is_refused_naming_the_keys(world, tmp_path):
    out = tmp_path / "run"
    host_dir = tmp_path / "host"
    shutil.copytree(world[2], host_dir)
    run_grid(config(world, out, repairs=[], host=str(host_dir)), progress=False)
    with pytest.raises(ValueError, match=r"max_frames 0 -> 1; split 'val' -> 'train'"):
        run_grid(config(world, out, repairs=[], host=str(host_dir), split="train", max_frames=1), progress=False)
    shutil.rmtree(host_dir)
    tiny_host(host_dir, seed=1)  # other weights behind the same folder
    before = stamps(out)
    with pytest.raises(ValueError, match="host fingerprint .* the host changed since its cells were computed"):
        run_grid(config(world, out, repairs=[], host=str(host_dir)), progress=False)
    assert stamps(out) == before


def test_a_run_folder_grows_with_models_corruptions_and_severities(world, tmp_path):
    root = world[0]
    out = tmp_path / "run"
    run_grid(config(world, out), progress=False)
    before = stamps(out)
    bigger = config(world, out, repairs=[f"BFR={root / 'identity'}", f"moved={root / 'perturbed'}"],
                    corruptions=["gaussian_c", "density"], severities=(1, 2))
    run_grid(bigger, progress=False)
    after = stamps(out)
    assert all(after[k] == v for k, v in before.items())  # every finished cell reused, untouched
    spec = read(out / "grid.json")
    assert [m["name"] for m in spec["config"]["models"]] == ["host", "BFR", "moved"]
    assert spec["cells"] == [[CLEAN, 0], ["gaussian_c", 1], ["gaussian_c", 2], ["density", 1], ["density", 2]]
    run = Run.load(out)
    assert len(run.cells) == 3 * 5
    # a later run of the small grid keeps the grown folder's cells and models
    run_grid(config(world, out), progress=False)
    assert read(out / "grid.json")["cells"] == spec["cells"]


def test_a_variant_from_a_file_cannot_leave_the_run_folder(world, tmp_path):
    root = world[0]
    hostile = tmp_path / "hostile"
    shutil.copytree(root / "identity", hostile)
    meta = read(hostile / "repair.json")
    meta["variant"] = "/../../../../escaped"
    (hostile / "repair.json").write_text(json.dumps(meta))
    with pytest.raises(ValueError, match="model name 'BFR-/../../../../ESCAPED' cannot be used as a file name"):
        main(["grid", "--host", str(world[2]), "--data", str(world[1]), "--repair", str(hostile),
              "--out", str(tmp_path / "a" / "b" / "run"), "--names", "gaussian_c", "--severities", "1"])
    assert not list(tmp_path.rglob("ESCAPED*"))


def test_ctrl_c_says_how_many_cells_are_done(world, tmp_path, capsys, monkeypatch):
    import bfr.bench.grid as grid

    run_cell, calls = grid.run_cell, []

    def interrupted(*args, **kw):
        calls.append(1)
        if len(calls) == 2:
            raise KeyboardInterrupt
        return run_cell(*args, **kw)

    monkeypatch.setattr(grid, "run_cell", interrupted)
    argv = ["grid", "--host", str(world[2]), "--data", str(world[1]), "--out", str(tmp_path / "run"),
            "--names", "gaussian_c", "--severities", "1"]
    assert main(argv, report_errors=True) == 130
    err = capsys.readouterr().err
    assert "interrupted: 1/2 cells done in " in err and "rerun to resume" in err and "Traceback" not in err

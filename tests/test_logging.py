"""Log messages a user reads: checkpoints name their final folder, the grid logs one line per cell."""
from __future__ import annotations

import logging

from bfr.bench.grid import GridConfig, ModelSpec, cell_dir, run_grid
from bfr.training.repair import RepairTrainConfig, train_repair


def test_checkpoint_log_names_the_final_folder_not_the_temporary_one(tiny_world, tmp_path, caplog):
    data, host = tiny_world
    cfg = RepairTrainConfig(host=str(host), data=str(data), variant="c", out=str(tmp_path / "run"), epochs=1,
                            batch_size=2, threads=1, bottleneck=8, max_steps=1)
    with caplog.at_level(logging.DEBUG, logger="bfr"):
        train_repair(cfg, resume=False)
    info = [r.getMessage() for r in caplog.records if r.levelno >= logging.INFO]
    assert not any(".tmp" in m for m in info), info
    assert f"saved BFR-c epoch 1 to {tmp_path / 'run' / 'epoch_001'}" in info


def test_grid_logs_one_line_per_cell(tiny_world, tmp_path, caplog):
    data, host = tiny_world
    # two models (the bare host twice) scored in every cell
    cfg = GridConfig(host=str(host), models=[ModelSpec("host"), ModelSpec("again")], data=str(data),
                     out=str(tmp_path / "run"), corruptions=["fog"], severities=(1,), batch_size=2)
    with caplog.at_level(logging.INFO, logger="bfr.bench.grid"):
        run_grid(cfg, progress=False)
    lines = [r.getMessage() for r in caplog.records if r.name == "bfr.bench.grid" and "Car_3d" in r.getMessage()]
    assert len(lines) == len(cfg.cells()) == 2
    assert lines[1].startswith("fog s1 (2 frames), Car_3d/moderate_R40: host ") and ", again " in lines[1]
    assert (cell_dir(cfg.out, "fog", 1) / "again.json").is_file()

"""Nothing lost, nothing silent: run folders a training run did not write, non-finite losses and
weights, atomic-write modes, severities given as floats, one-line CLI errors; one writer per folder,
folders written whole, results recomputed or refused when what they were made from changed, and every
input (flag, JSON field, dataset table, point file) checked before it costs memory."""
from __future__ import annotations

import json
import os
import stat

import numpy as np
import pytest
import torch

import bfr
from bfr.runs import NonFiniteLossError, latest_checkpoint, save_checkpoint
from bfr.cli import main
from bfr.corrupt import apply, info
from bfr.data._io import (
    FolderBusyError, OutputFolderError, atomic_write_bytes, atomic_write_text, check_name, check_output_folder,
    writer_lock,
)
from bfr.host.recipes import recipe_for_host
from bfr.models.checkpoint import load_host
from bfr.training.repair import RepairObjective, RepairTrainConfig, train_repair

from _corrupt_frames import kitti_frame
from _world import tiny_host


def repair_config(tiny_world, out, **kw) -> RepairTrainConfig:
    data, host_dir = tiny_world
    base = dict(host=str(host_dir), data=str(data), variant="c", out=str(out), epochs=1, batch_size=2,
                threads=1, bottleneck=8, camera_p=1.0)
    return RepairTrainConfig(**{**base, **kw})


# --- run folders -----------------------------------------------------------------------------------

def test_repair_refuses_a_folder_of_epoch_folders_it_did_not_write(tiny_world, tmp_path):
    out = tmp_path / "X"
    for name in ("epoch_000", "epoch_005"):
        (out / name).mkdir(parents=True)
        (out / name / "notes.txt").write_text("the user's own files\n")
    with pytest.raises(OutputFolderError, match="not empty and not written by"):
        train_repair(repair_config(tiny_world, out), resume=True)
    assert sorted(p.name for p in out.iterdir()) == ["epoch_000", "epoch_005"]
    assert (out / "epoch_005" / "notes.txt").read_text() == "the user's own files\n"


def test_pruning_keeps_later_epochs_and_the_new_one(tmp_path):
    """A run folder with a later epoch (another run's, or a longer one) keeps it, and the epoch just
    written is never pruned: only the run's older epochs beyond ``keep`` go."""
    param = torch.nn.Parameter(torch.zeros(2))
    opt = torch.optim.AdamW([param])
    save_checkpoint(tmp_path, {"epoch": 5}, lambda d: None, opt)
    for epoch in (1, 2, 3):
        save_checkpoint(tmp_path, {"epoch": epoch}, lambda d: None, opt)
        assert (tmp_path / f"epoch_{epoch:03d}").is_dir()
        assert latest_checkpoint(tmp_path) == tmp_path / f"epoch_{epoch:03d}"
    assert sorted(p.name for p in tmp_path.glob("epoch_*")) == ["epoch_002", "epoch_003", "epoch_005"]


def test_an_epoch_folder_the_run_did_not_write_is_not_replaced(tmp_path):
    param = torch.nn.Parameter(torch.zeros(2))
    opt = torch.optim.AdamW([param])
    save_checkpoint(tmp_path, {"epoch": 1}, lambda d: None, opt)
    (tmp_path / "epoch_002").mkdir()
    (tmp_path / "epoch_002" / "mine.txt").write_text("keep\n")
    with pytest.raises(OutputFolderError, match="epoch_002: exists but is no epoch folder"):
        save_checkpoint(tmp_path, {"epoch": 2}, lambda d: None, opt)
    assert (tmp_path / "epoch_002" / "mine.txt").read_text() == "keep\n"
    assert latest_checkpoint(tmp_path).name == "epoch_001"


def test_non_finite_loss_stops_repair_training_with_the_last_good_checkpoint(tiny_world, tmp_path, monkeypatch):
    forward, calls = RepairObjective.forward, []

    def diverging(self, *args):
        total, terms = forward(self, *args)
        calls.append(1)
        return (total * float("nan") if len(calls) > 1 else total), terms

    monkeypatch.setattr(RepairObjective, "forward", diverging)
    out = tmp_path / "run"
    with pytest.raises(NonFiniteLossError, match=r"loss is nan at step 2.*last good checkpoint is .*epoch_001"):
        train_repair(repair_config(tiny_world, out, epochs=3), resume=False)
    assert latest_checkpoint(out).name == "epoch_001" and not (out / "epoch_002").exists()
    _, host_dir = tiny_world
    loaded = bfr.load_repair(load_host(host_dir), latest_checkpoint(out))  # finite weights load
    assert all(torch.isfinite(p).all() for p in loaded.repairs.parameters())


def test_non_finite_loss_stops_host_training(tmp_path, monkeypatch, kitti_fixture_root):
    from bfr.models.base import FusionHost
    from bfr.training.host import HostTrainConfig, train_host

    loss, calls = FusionHost.loss, []

    def diverging(self, batch):
        total, terms = loss(self, batch)
        calls.append(1)
        return (total * float("inf") if len(calls) > 2 else total), terms

    monkeypatch.setattr(FusionHost, "loss", diverging)
    cfg = HostTrainConfig(data=str(kitti_fixture_root), out=str(tmp_path / "host"), epochs=3, batch_size=1,
                      train_split="val", val_frames=0, warmup_steps=1, threads=1,
                      host={"image_size": [32, 96], "grid": {"x_range": [0.0, 25.6], "y_range": [-12.8, 12.8],
                                                             "z_range": [-3.0, 1.0], "cell": 0.8}})
    with pytest.raises(NonFiniteLossError, match="loss is inf at step 3"):
        train_host(cfg)
    assert latest_checkpoint(tmp_path / "host").name == "epoch_001"


def test_load_repair_refuses_nan_weights(tiny_world, tmp_path):
    _, host_dir = tiny_world
    host = load_host(host_dir)
    repaired = bfr.attach(host, recipe_for_host(host, "c", bottleneck=8))
    with torch.no_grad():
        next(iter(repaired.repairs.parameters())).fill_(float("nan"))
    repaired.save_repair(tmp_path / "nan")
    with pytest.raises(bfr.RepairCheckpointError, match="NaN or inf"):
        bfr.load_repair(load_host(host_dir), tmp_path / "nan")


def test_wrong_host_message_names_no_option_the_commands_lack(tiny_world, tmp_path):
    _, host_dir = tiny_world
    host = load_host(host_dir)
    bfr.attach(host, recipe_for_host(host, "c", bottleneck=8)).save_repair(tmp_path / "r")
    other = tiny_host(tmp_path / "other", seed=1)
    with pytest.raises(bfr.RepairCheckpointError, match="trained on another host") as err:
        bfr.load_repair(load_host(other), tmp_path / "r")
    assert "strict=False" not in str(err.value)


def test_verify_identity_compares_numpy_predictions(tiny_world):
    """The README's ``verify_identity(batch, method="predict")``: the hosts predict numpy annos."""
    _, host_dir = tiny_world
    host = load_host(host_dir).eval()
    repaired = bfr.attach(host, recipe_for_host(host, "cl", bottleneck=8))
    batch = host.preprocess([kitti_frame("000008")])
    report = repaired.verify_identity(batch, method="predict")
    assert report.ok and report.tensors > 0
    with torch.no_grad():
        for p in repaired.trainable_parameters():
            p.add_(0.5)
    with pytest.raises(bfr.IdentityError):
        repaired.verify_identity(batch, method="predict")


# --- writes -----------------------------------------------------------------------------------------

@pytest.mark.parametrize("umask", [0o022, 0o002])
def test_atomic_writes_get_the_umask_mode(tmp_path, umask):
    old = os.umask(umask)
    try:
        atomic_write_text(tmp_path / "report.json", "{}\n")
        plain = tmp_path / "plain.txt"
        plain.write_text("x")
    finally:
        os.umask(old)
    mode = stat.S_IMODE((tmp_path / "report.json").stat().st_mode)
    assert mode == 0o666 & ~umask == stat.S_IMODE(plain.stat().st_mode)


def test_stale_temporaries_of_killed_writers_are_removed(tmp_path):
    dead = tmp_path / f".bfr-tmp-{2 ** 22 + 17}-points.bin"  # above any pid_max: no such process
    dead_folder = tmp_path / f".bfr-tmp-{2 ** 22 + 18}-epoch_001"  # a folder written whole
    alive = tmp_path / f".bfr-tmp-{os.getppid()}-points.bin"  # a running process may still write it
    dead_folder.mkdir()
    (dead_folder / "state.json").write_text("{")
    for p in (dead, alive):
        p.write_bytes(b"half")
    atomic_write_bytes(tmp_path / "points.bin", b"\0" * 16)
    assert not dead.exists() and not dead_folder.exists() and alive.exists()
    assert sorted(p.name for p in tmp_path.iterdir() if not p.name.startswith(".")) == ["points.bin"]


@pytest.mark.parametrize("name", [".notes.tmp", ".notes.20240101.tmp", f".points.bin.{2 ** 22 + 17}.tmp",
                                  ".bfr-tmp-notes"])
def test_a_users_hidden_file_is_no_temporary(tmp_path, name):
    """Only ``.bfr-tmp-<pid>-<name>`` is a writer's temporary: a user's ``.notes.20240101.tmp`` (a dead
    pid by its digits) stays, and an output folder holding it is not this tool's."""
    (tmp_path / name).write_text("mine\n")
    atomic_write_bytes(tmp_path / "points.bin", b"\0" * 16)
    assert (tmp_path / name).read_text() == "mine\n"
    (tmp_path / "points.bin").unlink()
    with pytest.raises(OutputFolderError, match="not empty and not written by"):
        check_output_folder(tmp_path, ["grid.json"], "bfr grid")


@pytest.mark.parametrize("name", ["BFR-/../../../../ESCAPED", "..", ".hidden", "a/b", "", "x\\y"])
def test_names_that_become_paths_are_validated(name):
    with pytest.raises(ValueError, match="cannot be used as a file name"):
        check_name(name, "model name")


def test_imagesets_refuse_a_split_that_leaves_the_folder(tmp_path):
    from bfr.data.kitti import write_imagesets

    with pytest.raises(ValueError, match="split name"):
        write_imagesets(tmp_path / "root", {"../../escaped": ["000000"]})
    assert not (tmp_path / "escaped.txt").exists()


# --- corruption registry -----------------------------------------------------------------------------

def test_float_severity_gives_the_same_bytes():
    frame = kitti_frame("000000")
    a = apply(frame, "gaussian_c", 3, seed=1)
    b = apply(frame, "gaussian_c", 3.0, seed=1)
    c = apply(frame, "gaussian_c", np.int64(3), seed=1)
    assert np.array_equal(a.images["image_2"], b.images["image_2"])
    assert np.array_equal(a.images["image_2"], c.images["image_2"])
    for bad in (2.5, True, "3"):
        with pytest.raises(ValueError, match="severity must be an integer"):
            apply(frame, "gaussian_c", bad)


def test_unknown_corruption_suggests_the_closest():
    with pytest.raises(KeyError, match="did you mean 'fog'") as err:
        info("fogg")
    assert "gaussian_c" not in str(err.value)  # no list of every name


# --- command line -------------------------------------------------------------------------------------

def one_line_error(capsys, argv: list[str], expect: str) -> None:
    assert main(argv, report_errors=True) == 2
    err = capsys.readouterr().err
    lines = [line for line in err.splitlines() if line.strip() and " INFO " not in line]
    assert lines and lines[-1].startswith("error: ") and expect in lines[-1], err
    assert "Traceback" not in err and sum(line.startswith("error: ") for line in lines) == 1


def test_user_errors_are_one_line_with_exit_2(tiny_world, tmp_path, capsys, kitti_eval_vectors):
    data, host_dir = tiny_world
    one_line_error(capsys, ["grid", "--host", str(tmp_path / "nohost"), "--data", str(data),
                            "--out", str(tmp_path / "g")], "no host config")
    one_line_error(capsys, ["corrupt", "--data", str(data), "--out", str(tmp_path / "c"), "--names", "fogg",
                            "--workers", "1"], "did you mean 'fog'")
    one_line_error(capsys, ["repair", "--host", str(host_dir), "--data", str(data), "--split", "nosuch",
                            "--out", str(tmp_path / "r")], "no ImageSets file for split 'nosuch'")
    one_line_error(capsys, ["eval", "kitti", "--gt", str(kitti_eval_vectors / "set_a" / "gt"),
                            "--dt", str(tmp_path / "nodt")], "nodt")
    with pytest.raises(KeyError):  # --debug shows the traceback
        main(["corrupt", "--data", str(data), "--out", str(tmp_path / "c"), "--names", "fogg", "--workers", "1",
              "--debug"], report_errors=True)


def test_multicorrupt_suite_finishes_on_kitti(kitti_fixture_root, tmp_path, caplog):
    """KITTI object frames have no previous sample: the suite skips temporal misalignment (saying so)
    and writes the other nine; asked for by name, it fails naming what it needs."""
    out = tmp_path / "mc"
    assert main(["corrupt", "--data", str(kitti_fixture_root), "--out", str(out), "--suite", "multicorrupt",
                 "--severities", "1", "--frame-ids", "000000", "--workers", "1"]) == 0
    written = json.loads((out / "kitti_c" / "manifest.json").read_text())["corruptions"]
    assert len(written) == 9 and "mc_temporal_misalignment" not in written
    assert "mc_temporal_misalignment needs the previous sample" in caplog.text
    with pytest.raises(RuntimeError, match="needs the previous sample"):
        main(["corrupt", "--data", str(kitti_fixture_root), "--out", str(out), "--names",
              "mc_temporal_misalignment", "--severities", "1", "--workers", "1"])


# --- one writer per folder, whole folders, own temporaries ----------------------------------------------

def test_a_second_writer_of_a_folder_is_refused_with_the_holders_pid(tiny_world, tmp_path):
    """A training run holds its folder's writer lock for its life: a second one is refused, naming the
    holder's pid, and writes nothing. A grid's shards lock their own part, so other shards run beside them."""
    from bfr.bench.grid import GridConfig, ModelSpec, run_grid

    out = tmp_path / "rcs"
    with writer_lock(out):
        with pytest.raises(FolderBusyError, match=rf"{out}: another bfr command \(pid {os.getpid()}\)"):
            train_repair(repair_config(tiny_world, out))
    assert sorted(p.name for p in out.iterdir()) == [".bfr-lock"]
    data, host_dir = tiny_world
    cfg = GridConfig(host=str(host_dir), models=[ModelSpec("host")], data=str(data), corruptions=["density"],
                     out=str(tmp_path / "g"), batch_size=2)
    with writer_lock(cfg.out, part="shard-0-of-1"):
        with pytest.raises(FolderBusyError, match="pid"):
            run_grid(cfg, progress=False)
        with writer_lock(cfg.out, part="shard-1-of-2"):  # another part of the same folder: no conflict
            pass
    assert not (tmp_path / "g" / "cells").exists()


KILL_WHILE_SAVING = """
import os, signal, sys
import bfr
from bfr.cli import main

save = bfr.RepairedHost.save_repair

def killed(self, folder):
    save(self, folder)
    os.kill(os.getpid(), signal.SIGKILL)  # dies with the epoch half written

bfr.RepairedHost.save_repair = killed
main(sys.argv[1:])
"""


def test_a_run_killed_while_saving_its_first_epoch_resumes(tiny_world, tmp_path):
    import subprocess
    import sys

    data, host_dir = tiny_world
    out = tmp_path / "rk"
    argv = ["repair", "--host", str(host_dir), "--data", str(data), "--variant", "c", "--epochs", "1",
            "--batch-size", "2", "--threads", "1", "--bottleneck", "8", "--out", str(out)]
    killed = subprocess.run([sys.executable, "-c", KILL_WHILE_SAVING, *argv], capture_output=True)
    assert killed.returncode == -9, killed.stderr.decode()[-2000:]
    assert latest_checkpoint(out) is None and any(p.name.endswith("epoch_001") for p in out.iterdir())
    assert main(argv) == 0  # the same command again: resumes, and the killed run's temporary is gone
    assert latest_checkpoint(out) == out / "epoch_001"
    assert sorted(p.name for p in out.iterdir()) == [".bfr-lock", "epoch_001", "latest.json"]


@pytest.fixture(scope="module")
def host_grid(tiny_world, tmp_path_factory):
    """A grid run of the tiny host on the density cell (both frames), with its report, and an
    identity BFR-C repair of the host ready to be added to it."""
    from bfr.bench.grid import GridConfig, ModelSpec, run_grid
    from bfr.bench.report import write_report

    data, host_dir = tiny_world
    root = tmp_path_factory.mktemp("host_grid")
    host = load_host(host_dir)
    bfr.attach(host, recipe_for_host(host, "c", bottleneck=8)).save_repair(root / "identity")
    cfg = GridConfig(host=str(host_dir), models=[ModelSpec("host")], data=str(data), corruptions=["density"],
                     out=str(root / "run"), batch_size=2)
    run_grid(cfg, progress=False)
    write_report(cfg.out, bootstrap=5, progress=False)
    return cfg, root / "identity"


def copy_of(host_grid, tmp_path):
    """A copy of the module's grid run folder (its config with ``out`` there)."""
    import dataclasses
    import shutil

    cfg, repair = host_grid
    shutil.copytree(cfg.out, tmp_path / "run")
    return dataclasses.replace(cfg, out=str(tmp_path / "run")), repair


def test_a_report_killed_midway_leaves_the_previous_report_whole(host_grid, tmp_path, monkeypatch):
    import dataclasses

    from bfr.bench import report
    from bfr.bench.grid import ModelSpec, run_grid

    cfg, repair = copy_of(host_grid, tmp_path)
    run = tmp_path / "run"
    before = {p.name: p.read_bytes() for p in (run / "report").iterdir() if p.is_file()}
    assert "host" in before["table.md"].decode() and "BFR-C" not in before["table.md"].decode()
    run_grid(dataclasses.replace(cfg, models=cfg.models + [ModelSpec("BFR-C", repair=str(repair))]), progress=False)

    def killed(*args, **kwargs):
        raise KeyboardInterrupt  # as a kill after the tables are written, before the figures and the page

    monkeypatch.setattr(report, "figure_qualitative", killed)
    with pytest.raises(KeyboardInterrupt):
        report.write_report(run, bootstrap=5, progress=False)
    assert {p.name: p.read_bytes() for p in (run / "report").iterdir() if p.is_file()} == before
    assert sorted(p.name for p in run.iterdir() if p.name.startswith(".")) == [".bfr-lock"]
    monkeypatch.undo()
    out = report.write_report(run, bootstrap=5, progress=False)
    assert "BFR-C" in (out / "table.md").read_text() and "BFR-C" in (out / "index.html").read_text()
    assert "BFR-C" in json.loads((out / "report.json").read_text())["summary"]


def test_a_report_folder_that_is_a_link_is_refused(host_grid, tmp_path, capsys):
    import shutil

    copy_of(host_grid, tmp_path)
    victim = tmp_path / "victim"
    victim.mkdir()
    (victim / "table.md").write_text("the other folder's table\n")
    shutil.rmtree(tmp_path / "run" / "report")
    (tmp_path / "run" / "report").symlink_to(victim)
    one_line_error(capsys, ["report", str(tmp_path / "run"), "--bootstrap", "5"], "report: is a symbolic link")
    assert sorted(p.name for p in victim.iterdir()) == ["table.md"]
    assert (victim / "table.md").read_text() == "the other folder's table\n"


# --- what a result is derived from -------------------------------------------------------------------

def corrupt_argv(data, out, *more):
    return ["corrupt", "--data", str(data), "--out", str(out), "--names", "density", "--severities", "2",
            "--workers", "1", *more]


def test_a_changed_source_frame_is_rewritten_in_the_copy_and_a_stale_copy_is_refused(tiny_world, tmp_path,
                                                                                   kitti_fixture_root):
    import shutil

    from bfr.bench.grid import CLEAN, GridConfig, ModelSpec, cell_dir, run_grid
    from bfr.data.kitti import KittiDataset, read_label

    _, host_dir = tiny_world
    root = tmp_path / "kitti"
    shutil.copytree(kitti_fixture_root, root)
    assert main(corrupt_argv(root, root)) == 0
    label = root / "training" / "label_2" / "000008.txt"
    first = read_label(label)["name"][0]
    label.write_text(label.read_text().replace(first, "Van", 1))  # the source's first object is now a Van
    cfg = GridConfig(host=str(host_dir), models=[ModelSpec("host")], data=str(root), kittic=str(root),
                     corruptions=["density"], out=str(tmp_path / "g"), batch_size=2)
    with pytest.raises(ValueError, match=r"made from other source files than .* \(1 frame\(s\), e.g. 000008\)"):
        run_grid(cfg, progress=False)  # the copy still holds the Car: refused, not scored against it
    assert main(corrupt_argv(root, root)) == 0  # rewrites that frame, though its files exist
    copy = KittiDataset(root, "val", corruption="density", severity=2)
    assert copy["000008"].labels["name"][0] == "Van"
    run_grid(cfg, progress=False)
    gts = [json.loads((cell_dir(cfg.out, c, s) / "gt.json").read_text()) for c, s in ((CLEAN, 0), ("density", 2))]
    assert gts[0]["gt"][1]["name"][0] == gts[1]["gt"][1]["name"][0] == "Van"


def test_a_copy_takes_one_source_root(tmp_path, kitti_fixture_root):
    import shutil

    other = tmp_path / "other"
    shutil.copytree(kitti_fixture_root, other)
    (other / "ImageSets" / "val.txt").write_text("000008\n")
    out = tmp_path / "copy"
    assert main(corrupt_argv(kitti_fixture_root, out)) == 0
    with pytest.raises(ValueError, match=f"this copy was made from {kitti_fixture_root.resolve()}, not"):
        main(corrupt_argv(other, out))
    assert (out / "ImageSets" / "val.txt").read_text() == "000000\n000008\n"


@pytest.mark.parametrize("name", ["gt", "GT", "host", "clean"])
def test_names_a_grid_reserves_are_no_model_names(host_grid, tmp_path, capsys, name):
    cfg, repair = host_grid
    one_line_error(capsys, ["grid", "--host", cfg.host, "--data", cfg.data, "--names", "density", "--repair",
                            f"{name}={repair}", "--out", str(tmp_path / "gg")], f"model name {name!r} is reserved")
    assert not (tmp_path / "gg").exists()


def test_a_damaged_cell_file_is_named_and_recomputed(host_grid, tmp_path, capsys, caplog):
    from bfr.bench.grid import run_grid

    cfg, _ = copy_of(host_grid, tmp_path)
    cell = tmp_path / "run" / "cells" / "density_s2"

    def content(name):  # a result without its timing
        return {k: v for k, v in json.loads((cell / name).read_text()).items() if k != "seconds"}

    good = {name: content(name) for name in ("host.json", "gt.json")}
    torch.set_num_threads(1)  # as the fixture's grid ran (a command run by an earlier test may have set 2)
    for name, damage in (("host.json", lambda p: os.truncate(p, 100)), ("host.json", lambda p: p.write_text("{}")),
                         ("gt.json", lambda p: os.truncate(p, 10))):
        damage(cell / name)
        one_line_error(capsys, ["report", cfg.out, "--bootstrap", "5"], f"{cell / name}: not a")
        run_grid(cfg, progress=False)
        assert f"{cell / name}: not a" in caplog.text and "recomputing it" in caplog.text
        assert {n: content(n) for n in good} == good
        caplog.clear()


def test_an_unreadable_run_pointer_is_named(tiny_world, tmp_path, capsys):
    out = tmp_path / "run"
    out.mkdir()
    (out / "latest.json").write_text("")
    one_line_error(capsys, ["repair", "--host", str(tiny_world[1]), "--data", str(tiny_world[0]), "--out", str(out)],
                   f"{out / 'latest.json'}: not a valid run pointer (the file is empty")
    (out / "latest.json").write_text('{"epoch": 1}')
    with pytest.raises(OutputFolderError, match="latest.json: key 'dir' is None"):
        latest_checkpoint(out)


# --- every input checked before it costs -------------------------------------------------------------

def edited_checkpoint(source, out, file, key_path, value):
    """A copy of a checkpoint folder with one field of its JSON config set to ``value``."""
    import shutil

    shutil.copytree(source, out)
    meta = json.loads((out / file).read_text())
    d = meta["config"]
    for key in key_path[:-1]:
        d = d[key]
    d[key_path[-1]] = value
    (out / file).write_text(json.dumps(meta))
    return out


@pytest.fixture(scope="module")
def tiny_repair(tiny_world, tmp_path_factory):
    _, host_dir = tiny_world
    host = load_host(host_dir)
    return bfr.attach(host, recipe_for_host(host, "c", bottleneck=8)).save_repair(
        tmp_path_factory.mktemp("repair") / "c")


def test_a_json_field_of_another_type_is_refused_naming_file_and_field(tiny_world, tiny_repair, tmp_path, capsys):
    data, host_dir = tiny_world
    bad_repair = edited_checkpoint(tiny_repair, tmp_path / "r", "repair.json", ["camera", "bottleneck"], "64")
    with pytest.raises(bfr.RepairCheckpointError,
                       match=r"r/repair.json: CameraRepairConfig.bottleneck: expected an integer, got '64'"):
        bfr.load_repair(load_host(host_dir), bad_repair)
    bad_host = edited_checkpoint(host_dir, tmp_path / "h", "host.json", ["fpn_channels"], "32")
    one_line_error(capsys, ["eval-host", "--host", str(bad_host), "--data", str(data), "--threads", "1"],
                   "h/host.json: HostConfig.fpn_channels: expected an integer, got '32'")
    assert edited_checkpoint(host_dir, tmp_path / "h64", "host.json", ["fpn_channels"], 8.0)  # JSON's 8.0 is 8
    assert load_host(tmp_path / "h64").config.fpn_channels == 8


def test_a_config_that_does_not_fit_its_weights_allocates_nothing(tiny_world, tiny_repair, tmp_path, monkeypatch):
    """A repair / host config is built on the meta device and checked against the shapes in the
    safetensors header before anything is allocated (the constructors below fail if called otherwise)."""
    from bfr.models import checkpoint
    from bfr.repair.camera import CameraRepair

    _, host_dir = tiny_world
    built = CameraRepair.from_config.__func__

    def on_meta_only(cls, config):
        assert torch.empty(0).device.type == "meta", "a repair of this config was allocated"
        return built(cls, config)

    host = load_host(host_dir)
    bad = edited_checkpoint(tiny_repair, tmp_path / "r", "repair.json", ["camera", "bottleneck"], 1e9)
    monkeypatch.setattr(CameraRepair, "from_config", classmethod(on_meta_only))
    with pytest.raises(bfr.RepairCheckpointError, match=r"r/repair.json: does not fit the weights in .*repair"):
        bfr.load_repair(host, bad)
    monkeypatch.undo()
    pointfusion = checkpoint.HOSTS["pointfusion"]

    class MetaOnly(pointfusion):
        def __init__(self, config):
            assert config.fpn_channels < 1000 or torch.empty(0).device.type == "meta", "a host was allocated"
            super().__init__(config)

    monkeypatch.setitem(checkpoint.HOSTS, "pointfusion", MetaOnly)
    wide = edited_checkpoint(host_dir, tmp_path / "wide", "host.json", ["fpn_channels"], 1e8)
    with pytest.raises(ValueError, match=r"wide/host.json: does not fit the weights in .*host.safetensors: "
                                         r"\S+ is \[100000000.*\] by the config but \[8.*\] in the weights"):
        load_host(wide)
    fine = edited_checkpoint(host_dir, tmp_path / "fine", "host.json", ["grid", "cell"], 1e-6)
    with pytest.raises(ValueError, match=r"fine/host.json: HostConfig.grid: BevGrid.cell: 1e-06 m gives .* cells, "
                                         "more than 4096 along a side"):
        load_host(fine)


@pytest.mark.parametrize("argv, message", [
    (["grid", "--threads", "0"], "argument --threads: must be >= 1, got 0"),
    (["grid", "--threads", "-1"], "argument --threads: must be >= 1, got -1"),
    (["repair", "--threads", "0"], "argument --threads: must be >= 1, got 0"),
    (["grid", "--max-frames", "-1"], "argument --max-frames: must be >= 0, got -1"),
    (["grid", "--holdout", "-5"], "argument --holdout: must be >= 0, got -5"),
    (["grid", "--severities", "5-1"], "the range 5-1 selects nothing"),
    (["corrupt", "--severities", "5-1"], "the range 5-1 selects nothing"),
    (["repair", "--epochs", "0"], "argument --epochs: must be >= 1, got 0"),
    (["repair", "--epochs", "-1"], "argument --epochs: must be >= 1, got -1"),
    (["train-host", "--epochs", "0"], "argument --epochs: must be >= 1, got 0"),
    (["repair", "--camera-p", "1.5"], "argument --camera-p: must be <= 1, got 1.5"),
    (["grid", "--tent", "--tent-lr", "0"], "argument --tent-lr: must be > 0, got 0.0"),
])
def test_numeric_flags_are_checked_when_parsed(tiny_world, tmp_path, capsys, argv, message):
    data, host_dir = tiny_world
    common = {"grid": ["--host", str(host_dir), "--data", str(data)], "corrupt": ["--data", str(data)],
              "repair": ["--host", str(host_dir), "--data", str(data)], "train-host": ["--data", str(data)]}
    with pytest.raises(SystemExit) as exit_:
        main([argv[0], *common[argv[0]], "--out", str(tmp_path / "out"), *argv[1:]])
    assert exit_.value.code == 2 and message in capsys.readouterr().err
    assert not (tmp_path / "out").exists()


def test_a_field_out_of_range_is_refused_in_code_too():
    from bfr.bench.grid import GridConfig, ModelSpec

    with pytest.raises(ValueError, match="GridConfig.max_frames: must be >= 0, got -1"):
        GridConfig(host="h", models=[ModelSpec("host")], data="d", max_frames=-1)
    with pytest.raises(ValueError, match=r"GridConfig.severities\[0\]: must be >= 1, got 0"):
        GridConfig(host="h", models=[ModelSpec("host")], data="d", severities=(0, 1))
    with pytest.raises(ValueError, match="RepairTrainConfig.threads: expected an integer, got '2'"):
        RepairTrainConfig(host="h", data="d", threads="2")


def test_classes_the_host_does_not_detect_are_refused_before_any_cell(tiny_world, tmp_path, capsys):
    data, host_dir = tiny_world
    one_line_error(capsys, ["grid", "--host", str(host_dir), "--data", str(data), "--names", "density",
                            "--classes", "Pedestrian", "--out", str(tmp_path / "g")],
                   "--classes Pedestrian: the host")
    assert not (tmp_path / "g").exists()


def test_nuscenes_tables_errors_name_the_table_and_record(tmp_path):
    pytest.importorskip("nuscenes.nuscenes", reason="needs the optional nuscenes-devkit")
    import shutil

    from bfr.data.errors import DataFormatError
    from bfr.data.nuscenes import NuScenesDataset

    from _nuscenes_host import tiny_world as nuscenes_world

    clean = nuscenes_world(tmp_path / "nus", n_val=1, samples_per_scene=2)
    version = "v1.0-bfr-sim"

    def edited(name, table, edit):
        root = tmp_path / name
        shutil.copytree(clean, root, symlinks=True)
        path = root / (table if table == "splits.json" else f"{version}/{table}.json")
        records = json.loads(path.read_text())
        edit(records)
        path.write_text(json.dumps(records))
        return root

    unknown = edited("instance", "sample_annotation", lambda t: t[0].update(instance_token="no-such-instance"))
    with pytest.raises(DataFormatError, match=r"sample_annotation.json: record '\w+': instance_token "
                                              "'no-such-instance' is in no table"):
        NuScenesDataset(unknown, version, split="val")
    missing = edited("scene", "splits.json", lambda s: s["val"].append("sim-missing"))
    with pytest.raises(DataFormatError, match=r"splits.json: split 'val' names 1 scene\(s\) that .*scene.json does "
                                              "not hold, e.g. 'sim-missing'"):
        NuScenesDataset(missing, version, split="val")

    def escape(records):
        lidar = next(r for r in records if "LIDAR_TOP" in r["filename"] and r["is_key_frame"])
        lidar["filename"] = "../../../../etc/passwd"

    outside = edited("outside", "sample_data", escape)
    ds = NuScenesDataset(outside, version, split="val")
    with pytest.raises(ValueError, match=r"sample_data.json: record '\w+' filename: path '../../../../etc/passwd' "
                                         "leads outside the dataset root"):
        for i in range(len(ds)):
            ds[i]


def test_a_byte_order_mark_is_dropped(tmp_path, kitti_fixture_root):
    import shutil

    from bfr.data.kitti import KittiDataset

    root = tmp_path / "kitti"
    shutil.copytree(kitti_fixture_root, root)
    clean = KittiDataset(kitti_fixture_root, "val")["000008"]
    for path in (root / "training" / "label_2" / "000008.txt", root / "training" / "calib" / "000008.txt",
                 root / "ImageSets" / "val.txt"):
        path.write_bytes(b"\xef\xbb\xbf" + path.read_bytes())
    frame = KittiDataset(root, "val")["000008"]
    assert list(frame.labels["name"]) == list(clean.labels["name"]) and frame.labels["name"][0] == "Car"
    assert np.array_equal(frame.calib.P0, clean.calib.P0)
    assert KittiDataset(root, "val").frame_ids == ["000000", "000008"]


def test_corrupt_show_names_an_unknown_corruption(capsys, kitti_fixture_root, tmp_path):
    one_line_error(capsys, ["corrupt", "show", "--data", str(kitti_fixture_root), "--frame", "000008",
                            "--name", "fogg", "--out", str(tmp_path / "x.png")],
                   "unknown corruption 'fogg'; did you mean 'fog'")


def test_a_full_disk_names_the_file(tmp_path, kitti_fixture_root, capsys, monkeypatch):
    import errno

    real_fdopen = os.fdopen

    class FullDisk:
        def __init__(self, fd, *args):
            self.fh = real_fdopen(fd, *args)

        def __enter__(self):
            return self

        def __exit__(self, *exc):
            self.fh.close()

        def write(self, data):
            raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))

    monkeypatch.setattr(os, "fdopen", FullDisk)
    with pytest.raises(OSError, match="No space left on device") as err:
        atomic_write_text(tmp_path / "a" / "report.json", "{}")
    assert err.value.filename == str(tmp_path / "a" / "report.json") and err.value.errno == errno.ENOSPC
    assert list((tmp_path / "a").iterdir()) == []  # neither the file nor its temporary
    out = tmp_path / "c"
    one_line_error(capsys, corrupt_argv(kitti_fixture_root, out),
                   f"[Errno 28] No space left on device: '{out / 'kitti_c' / 'manifest.json'}'")


def test_a_frame_far_beyond_any_sensor_is_refused_before_it_is_read(tmp_path):
    from bfr.data.errors import DataFormatError
    from bfr.data.kitti import read_points

    path = tmp_path / "000000.bin"
    with open(path, "wb") as fh:
        fh.truncate(10_000_000 * 16)  # 10 million points, a sparse file: nothing is written
    with pytest.raises(DataFormatError, match=r"000000.bin: 10,000,000 points, more than the 2,000,000"):
        read_points(path)

"""Nothing lost, nothing silent: run folders a training run did not write, non-finite losses and
weights, atomic-write modes, severities given as floats, one-line CLI errors."""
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
from bfr.data._io import OutputFolderError, atomic_write_bytes, atomic_write_text, check_name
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
    dead = tmp_path / f".points.bin.{2 ** 22 + 17}.tmp"  # above any pid_max: no such process
    dead_other = tmp_path / f".labels.txt.{2 ** 22 + 18}.tmp"
    alive = tmp_path / f".points.bin.{os.getppid()}.tmp"  # a running process may still write it
    users = tmp_path / ".notes.tmp"  # not a name this tool gives its temporaries
    for p in (dead, dead_other, alive, users):
        p.write_bytes(b"half")
    atomic_write_bytes(tmp_path / "points.bin", b"\0" * 16)
    assert not dead.exists() and not dead_other.exists() and alive.exists() and users.exists()
    assert sorted(p.name for p in tmp_path.iterdir() if not p.name.startswith(".")) == ["points.bin"]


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

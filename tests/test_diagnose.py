"""``bfr diagnose``: the statistics against analytic cases and scipy, and the command end to end on the
real fixture frames with the tiny host (identity, constant-offset and perturbed repairs)."""
from __future__ import annotations

import json

import numpy as np
import pytest
import torch
from scipy.stats import mannwhitneyu

from bfr.bench.diagnose import Sites, auroc, cosine, mean_share, paired_stats, shared_sites
from bfr.cli import main

from _world import fixture_dataset, identity_and_perturbed_repairs, tiny_host

NAMES = ["density", "gaussian_c"]


def test_auroc_is_the_mann_whitney_statistic():
    rng = np.random.default_rng(0)
    pos, neg = rng.integers(0, 5, 40).astype(float), rng.integers(0, 4, 30).astype(float)  # many ties
    u = mannwhitneyu(pos, neg, alternative="two-sided").statistic
    assert auroc(pos, neg) == pytest.approx(u / (len(pos) * len(neg)), abs=1e-12)
    assert auroc([1.0, 1.0], [1.0]) == 0.5 and auroc([2.0], [1.0, 3.0]) == 0.5 and auroc([3.0], [1.0, 2.0]) == 1.0
    assert auroc([], [1.0]) is None


def test_statistics_on_hand_cases():
    # One channel, values 1 and 3: mean 2, share = 2 * 2^2 / (1 + 9) = 0.8.
    assert mean_share(torch.tensor([[[1.0], [3.0]]])) == pytest.approx(0.8)
    offset = torch.tensor([0.5, -2.0]).expand(1, 6, 2)
    assert mean_share(offset) == pytest.approx(1.0)
    assert np.isnan(cosine(torch.zeros(3), torch.ones(3)))
    # Sparse sites: rows (0, 1, 1) and (0, 2, 5) are in both clouds, in another order.
    a = Sites(torch.arange(6.0).view(1, 3, 2), np.array([[0, 1, 1], [0, 2, 5], [0, 7, 7]]))
    b = Sites(torch.arange(4.0).view(1, 2, 2), np.array([[0, 2, 5], [0, 1, 1]]))
    ia, ib = shared_sites(a, b)
    assert a.index[ia.numpy()].tolist() == b.index[ib.numpy()].tolist() and len(ia) == 2
    # A repaired tensor that is host + the same offset on both inputs.
    rep_a = Sites(a.values + torch.tensor([1.0, 2.0]), a.index)
    rep_b = Sites(b.values + torch.tensor([1.0, 2.0]), b.index)
    stats = paired_stats(a, rep_a, b, rep_b)
    assert stats["cos_offset"] == pytest.approx(1.0) and stats["mean_share"] == pytest.approx(1.0)
    assert stats["shared"] == pytest.approx(2 / 3)  # 2 sites in both of the 3 in either


@pytest.fixture(scope="module")
def world(tmp_path_factory, kitti_fixture_root):
    import bfr
    from bfr.corrupt import apply
    from bfr.data.kitti import KittiDataset, write_kittic_frame
    from bfr.host.recipes import recipe_for_host
    from bfr.models.checkpoint import load_host

    root = tmp_path_factory.mktemp("diagnose")
    data = fixture_dataset(kitti_fixture_root, root / "data")
    for frame in KittiDataset(data, split="val"):
        for name in NAMES:
            write_kittic_frame(data, name, 2, apply(frame, name, 2, seed=0))
    host_dir = identity_and_perturbed_repairs(root)
    # BFR-C whose residual is a constant per channel: restore conv weight 0, bias b, gamma 0.5.
    host = load_host(host_dir)
    offset = bfr.attach(host, recipe_for_host(host, "c", bottleneck=8))
    with torch.no_grad():
        for residual, gamma in zip(offset.camera_branch.module.residuals, offset.camera_branch.module.gammas):
            residual.restore.weight.zero_()
            residual.restore.bias.copy_(torch.linspace(-1, 1, residual.restore.bias.numel()))
            gamma.fill_(0.5)
    offset.save_repair(root / "offset")
    return root, data, host_dir


def test_command_end_to_end(world, tmp_path, capsys):
    root, data, host_dir = world
    out = tmp_path / "diag"
    argv = ["diagnose", "--host", str(host_dir), "--repair", f"ident={root / 'identity'}", "--repair",
            f"moved={root / 'perturbed'}", "--repair", f"offset={root / 'offset'}", "--data", str(data),
            "--split", "val", "--kittic", str(data), "--names", ",".join(NAMES), "--out", str(out), "--threads", "1"]
    assert main(argv) == 0
    printed = capsys.readouterr().out
    result = json.loads((out / "diagnose.json").read_text())
    assert (out / "diagnose.md").read_text().strip() in printed
    assert result["frames"] == 2 and result["frame_ids"] == ["000000", "000008"]
    ident, moved, offset = (result["repairs"][m] for m in ("ident", "moved", "offset"))
    assert set(ident["boundaries"]) == {"camera/L0", "camera/L1", "camera/L2", "lidar_0"}
    for b in ident["boundaries"].values():  # gamma = 0: delta is exactly zero
        assert b["clean"]["ratio_clean"] == 0.0 and b["gamma"]["max_abs"] == 0.0
        assert all(s["ratio"] == 0.0 and s["cos_offset"] is None for s in b["corruptions"].values())
    for key in ("camera/L0", "camera/L1", "camera/L2"):
        b = offset["boundaries"][key]
        assert b["gamma"]["mean_abs"] == pytest.approx(0.5)
        assert b["clean"]["mean_share_clean"] == pytest.approx(1.0)
        for s in b["corruptions"].values():
            assert s["cos_offset"] == pytest.approx(1.0) and s["mean_share"] == pytest.approx(1.0)
    # The camera noise moves camera features only; density moves the pillars (fewer shared sites).
    assert offset["boundaries"]["camera/L0"]["corruptions"]["gaussian_c"]["shift"] > 0
    assert moved["boundaries"]["lidar_0"]["corruptions"]["density"]["shared"] < 1
    assert moved["boundaries"]["lidar_0"]["clean"]["ratio_clean"] > 0
    routing = moved["routing"]["lidar_0"]
    assert routing["sources"] == ["anchor", "neighbour", "mlp"]
    assert sum(routing["cells"]["clean"]["weights"]) == pytest.approx(1.0)
    assert all(0 <= a <= 1 for a in routing["cells"]["density"]["auroc"])
    assert list(routing["families"]) == ["Sensor"] and routing["families"]["Sensor"]["corruptions"] == ["density"]

    # A repair of another host, and a corruption without KITTI-C files: one error line, exit 2.
    other = tiny_host(tmp_path / "other", seed=1)
    bad = [a if a != str(host_dir) else str(other) for a in argv]
    assert main(bad + ["--out", str(tmp_path / "x")], report_errors=True) == 2
    assert capsys.readouterr().err.startswith("error: ")
    assert main(argv[:-6] + ["--names", "fog", "--out", str(tmp_path / "y"), "--threads", "1"],
                report_errors=True) == 2
    err = capsys.readouterr().err
    assert err.startswith("error: ") and "fog" in err and err.count("\n") == 1

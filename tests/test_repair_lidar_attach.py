"""BFR-L attached to a frozen host through ``bfr.attach``: exact identity alone and with
BFR-C, live boundaries, training gradients confined to the repair, save / load."""
from __future__ import annotations

import pytest
import torch

import bfr
from bfr.host.toy import toy_batch
from bfr.repair.losses import lidar_losses

POINTS = ":input[0]['points']"
DENSE = bfr.LidarRepairConfig(
    "pts_bbox_head.transformer:input[0]", 32, points=POINTS, candidate_hidden=8,
    grid={"range": [0.0, -20.0, 40.0, 20.0], "cell": [1.25, 1.25]},  # the toy host's 32 x 32 BEV
    range_image={"beams": 8, "azimuth_bins": 64, "fov_deg": [-25.0, 5.0]})
SPARSE = bfr.LidarRepairConfig("backbone_3d.conv3[0]", 32, kind="sparse", candidates=["neighbour", "mlp"],
                               sparse_dims=2)  # pillar indices [batch, y, x]
CAMERA = bfr.CameraRepairConfig("img_neck", [16, 16, 8], bottleneck=8, groups=4)

VARIANTS = {
    "dense BFR-L": bfr.RepairConfig(lidar=[DENSE]),
    "sparse BFR-L": bfr.RepairConfig(lidar=[SPARSE]),
    "sparse + dense BFR-L": bfr.RepairConfig(lidar=[SPARSE, DENSE]),
    "BFR-CL (dense)": bfr.RepairConfig(camera=CAMERA, lidar=[DENSE]),
    "BFR-CL (sparse)": bfr.RepairConfig(camera=CAMERA, lidar=[SPARSE]),
}


def test_repairs_are_addressed_as_branches(toy_host):
    config = bfr.RepairConfig(camera=CAMERA, lidar=[SPARSE, DENSE])
    repaired = bfr.attach(toy_host(), config)
    assert [b.name for b in repaired.branches] == ["camera", "lidar_0", "lidar_1"]  # the saved weights' prefixes
    assert repaired.camera_branch.config is config.camera and repaired.camera_branch.lr == CAMERA.lr
    assert [b.config for b in repaired.lidar_branches] == [SPARSE, DENSE]
    assert all(b.module is repaired.repairs[b.name] for b in repaired.branches)
    routing = repaired.lidar_branches[0].module.router(torch.zeros(3, 32), [torch.ones(3, 32)] * 2)
    assert routing.weights.shape == (3, 3) and routing.rho.shape == (3, 2) and torch.equal(routing.out, routing[0])


def scale_lidar_gammas(repaired: bfr.RepairedHost, value: float) -> None:
    with torch.no_grad():
        for branch in repaired.lidar_branches:
            branch.module.router.gamma.fill_(value)


@pytest.mark.parametrize("variant", list(VARIANTS))
def test_identity_at_init_and_live_boundary(variant, attach_at_identity, assert_live):
    repaired, batch, ref = attach_at_identity(VARIANTS[variant])
    assert repaired.verify_identity(batch).ok
    repaired.train()  # training mode too (aux terms computed) leaves the output bitwise unchanged
    out = repaired(batch)
    assert all(torch.equal(ref[k], out[k]) for k in ref)
    for branch in repaired.lidar_branches:
        assert branch.module.aux and branch.module.rho is not None
    repaired.eval()
    scale_lidar_gammas(repaired, 0.5)
    assert_live(repaired, batch, ref)


def test_training_step_reaches_repair_only(toy_host):
    host = toy_host()
    batch = toy_batch(host)
    host_state = {k: v.clone() for k, v in host.state_dict().items()}
    repaired = bfr.attach(host, bfr.RepairConfig(camera=CAMERA, lidar=[SPARSE, DENSE]))
    scale_lidar_gammas(repaired, 0.1)  # as after a few steps: the write-back is open
    repaired.train()
    loss = repaired.loss(batch)
    clean = torch.tensor([True, False])
    for i, cfg in enumerate(repaired.config.lidar):
        terms = lidar_losses(repaired.repairs[f"lidar_{i}"], cfg, clean)
        assert set(terms) >= {"lidar_balance", "lidar_layerscale", "lidar_residual"}
        loss = loss + sum(terms.values())
    loss.backward()
    assert all(p.grad is None for p in host.parameters())
    for i in (0, 1):
        lidar = repaired.repairs[f"lidar_{i}"]
        for n, p in lidar.named_parameters():
            assert p.grad is not None and p.grad.abs().sum() > 0, f"lidar_{i}.{n}"
    torch.optim.SGD(repaired.trainable_parameters(), lr=0.1).step()
    assert all(torch.equal(host_state[k], v) for k, v in host.state_dict().items())


def test_save_load_round_trip_with_lidar(tmp_path, toy_host):
    host = toy_host()
    batch = toy_batch(host)
    repaired = bfr.attach(host, bfr.RepairConfig(lidar=[SPARSE, DENSE]))
    scale_lidar_gammas(repaired, 0.3)
    with torch.no_grad():
        ref = repaired(batch)
    out_dir = repaired.save_repair(tmp_path / "bfr_l")
    loaded = bfr.load_repair(toy_host(), out_dir)
    with torch.no_grad():
        again = loaded(batch)
    assert all(torch.equal(ref[k], again[k]) for k in ref)
    assert loaded.config.lidar[1].range_image == DENSE.range_image


@pytest.mark.parametrize("lidar", [[SPARSE], [DENSE]], ids=["sparse", "dense"])
def test_short_training_lowers_the_detection_loss(lidar, toy_host):
    """From the exact-identity start, a few AdamW steps through the frozen host's own loss help."""
    host = toy_host()
    batch = toy_batch(host, seed=3)
    repaired = bfr.attach(host, bfr.RepairConfig(lidar=lidar)).train()
    opt = torch.optim.AdamW(repaired.trainable_parameters(), lr=3e-2)
    with torch.no_grad():
        start = repaired.loss(batch).item()
    for _ in range(15):
        opt.zero_grad()
        loss = repaired.loss(batch) + sum(lidar_losses(repaired.repairs["lidar_0"], lidar[0],
                                                       torch.tensor([False, False])).values())
        loss.backward()
        opt.step()
    with torch.no_grad():
        end = repaired.loss(batch).item()
    assert end < start  # the toy targets are random, so the gain is small but must be there
    assert repaired.repairs["lidar_0"].router.gamma.abs().sum() > 0

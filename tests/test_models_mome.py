"""MoMEHost (bfr.models.mome) on the real nuScenes fixture keyframe: batch layout and projection,
the expert router, encode / decode of a hand-made box with velocity, both modalities live, overfitting,
the BFR recipes (identity, both camera levels reach the head, the repair objective), checkpoints and
``bfr train-host --model mome`` on a nuScenes-layout root."""
from __future__ import annotations

import json

import numpy as np
import pytest
import torch

import bfr
from bfr.data.boxes import Boxes3D
from bfr.data.nuscenes import CAMERAS, NuScenesDataset, read_sample_info
from bfr.eval.hosts import zero_camera
from bfr.host.freeze import fingerprint
from bfr.host.recipes import recipe_for_host
from bfr.host.selectors import Selector
from bfr.models import HOSTS, HostConfig, MoMEHost, load_host, save_host
from bfr.models.augment import transform_frame
from bfr.models.heads import build_targets, decode
from bfr.models.mome import EXPERTS

#: A MoMEHost small enough for CPU tests: +-25.6 m at 0.8 m (64 x 64 cells), six 64 x 176 views.
TINY = {"grid": {"x_range": [-25.6, 25.6], "y_range": [-25.6, 25.6], "z_range": [-5.0, 3.0], "cell": 0.8},
        "image_size": [64, 176], "image_channels": [8, 16, 16, 32], "fpn_channels": 16, "pillar_channels": 16,
        "camera_bev_channels": 16, "bev_channels": [16, 32], "head_channels": 32}


def tiny_host(seed: int = 0) -> MoMEHost:
    torch.manual_seed(seed)
    return MoMEHost(HostConfig.for_model("mome", **TINY))


@pytest.fixture(scope="module")
def frame(nuscenes_fixture_root):
    return read_sample_info(nuscenes_fixture_root / "sample_info.json")


@pytest.fixture(scope="module")
def host():
    return tiny_host().eval()


def test_defaults_and_the_kitti_hosts_configs_unchanged():
    cfg = HostConfig.for_model("mome")
    assert cfg.cameras == CAMERAS and cfg.fov_only is False
    assert cfg.grid.shape == (128, 128) and cfg.grid.x_range == (-51.2, 51.2) and cfg.grid.y_range == (-51.2, 51.2)
    assert {"car", "truck", "pedestrian", "bicycle"} <= set(cfg.classes)
    for model in ("pointfusion", "bevfusion"):
        assert HostConfig.for_model(model) == HostConfig(model=model)
    assert HOSTS["mome"] is MoMEHost
    with pytest.raises(ValueError, match="use_camera"):
        MoMEHost(HostConfig.for_model("mome", use_camera=False))
    with pytest.raises(ValueError, match="nuScenes detection classes"):
        MoMEHost(HostConfig.for_model("mome", classes=["Car"]))
    with pytest.raises(ValueError, match="overrides name 'bevfusion'"):
        HostConfig.for_model("mome", model="bevfusion")
    with pytest.raises(ValueError, match="unknown host model"):
        HostConfig.for_model("pointpillars")


def test_batch_layout_projection_and_intensity(host, frame):
    batch = host.preprocess([frame, frame])
    assert batch["images"].shape == (12, 3, 64, 176)
    assert batch["lidar2img"].shape == (2, 6, 3, 4)
    # Intensity 0-255 read as [0, 1]; x, y, z untouched; ring dropped.
    pts = batch["points"][0]
    assert pts.shape == (frame.points.shape[0], 4)
    assert np.array_equal(pts[:, :3].numpy(), frame.points[:, :3])
    assert np.allclose(pts[:, 3].numpy(), frame.points[:, 3] / 255.0) and float(pts[:, 3].max()) <= 1.0
    # lidar2img of view v maps a LiDAR point to the calibration's pixel, resized: u' = (u + 0.5) s - 0.5.
    xyz = np.asarray(frame.boxes)[:5, :3]
    for v, cam in enumerate(CAMERAS):
        uv, depth = frame.calib.lidar_to_img(xyz, cam)
        h, w = frame.images[cam].shape[:2]
        expect = np.stack([(uv[:, 0] + 0.5) * 176 / w - 0.5, (uv[:, 1] + 0.5) * 64 / h - 0.5], 1)
        hom = torch.from_numpy(xyz).float() @ batch["lidar2img"][0, v, :, :3].T + batch["lidar2img"][0, v, :, 3]
        assert np.allclose(hom[:, 2].numpy(), depth, rtol=1e-5, atol=1e-4)
        front = depth > 1
        assert np.allclose((hom[:, :2] / hom[:, 2:]).numpy()[front], expect[front], atol=1e-2)
    # Ground truth: the detection classes the host knows, with their (NaN-able) velocities.
    names = frame.labels["name"]
    keep = np.isin(names, host.config.classes)
    assert len(batch["gt"]["boxes"][0]) == keep.sum() > 0
    assert np.allclose(batch["gt"]["velocity"][0].numpy(), frame.labels["velocity"][keep], equal_nan=True)
    with pytest.raises(ValueError, match="CAM_BACK"):
        host.preprocess([frame.replace(images={k: v for k, v in frame.images.items() if k != "CAM_BACK"})])


def test_shapes_and_router_weights(host, frame):
    seen = {}
    hooks = [host.img_neck.register_forward_hook(lambda m, a, o: seen.__setitem__("neck", o)),
             host.lidar_bev.register_forward_hook(lambda m, a, o: seen.__setitem__("lidar", o))]
    out = host(host.preprocess([frame]))
    for h in hooks:
        h.remove()
    assert [tuple(x.shape) for x in seen["neck"]] == [(6, 16, 8, 22), (6, 16, 4, 11)]
    assert seen["lidar"].shape == (1, 16, 64, 64)
    assert out["heatmap"].shape == (1, 4, 32, 32) and out["reg"].shape == (1, 8, 32, 32)
    assert out["vel"].shape == (1, 2, 32, 32)
    w = out["router_weights"]
    assert w.shape == (1, len(EXPERTS), 64, 64) and (w >= 0).all()
    assert torch.allclose(w.sum(1), torch.ones(1, 64, 64))


def test_multi_view_lift_averages_the_views_that_see_each_cell(host, frame):
    """Constant maps c_v per view: each BEV cell gets the mean c_v over the (view, height) samples that
    fall inside view v's image, computed here from the calibration in numpy."""
    from bfr.models.bevfusion import CameraToBEV

    grid = bfr.BevGrid(x_range=(-25.6, 25.6), y_range=(-25.6, 25.6), z_range=None, cell=3.2)
    heights = (-1.0, 0.5)
    lift = CameraToBEV(grid, heights, 2, 2, in_image_only=True)
    lift.reduce = torch.nn.Identity()
    values = torch.arange(1.0, 7.0)  # view v reads v + 1 on level 0 and 10 (v + 1) on level 1
    levels = (values.view(6, 1, 1, 1).expand(6, 1, 4, 11).clone(),
              10 * values.view(6, 1, 1, 1).expand(6, 1, 2, 6).clone())
    lidar2img = host.preprocess([frame])["lidar2img"]
    got = lift(levels, lidar2img, (64, 176))[0]  # (2, ny, nx)

    centres = grid.cell_centres().reshape(-1, 2).numpy().astype(np.float64)
    total, count = np.zeros(len(centres)), np.zeros(len(centres))
    for z in heights:
        xyz = np.concatenate([centres, np.full((len(centres), 1), z)], 1)
        for v, cam in enumerate(CAMERAS):
            uv, depth = frame.calib.lidar_to_img(xyz, cam)
            h, w = frame.images[cam].shape[:2]
            seen = (depth > 0.1) & (uv[:, 0] >= -0.5) & (uv[:, 0] < w - 0.5) & (uv[:, 1] >= -0.5) & (uv[:, 1] < h - 0.5)
            total += seen * (v + 1)
            count += seen
    expect = (total / np.maximum(count, 1)).reshape(grid.ny, grid.nx)
    assert (count >= 1).mean() > 0.9  # the six views cover the grid (but the cells around the ego car)
    assert np.allclose(got[0].numpy(), expect, atol=1e-4)
    assert np.allclose(got[1].numpy(), 10 * expect, atol=1e-3)
    assert len(np.unique(np.round(expect, 3))) > 6  # overlaps between views average two of them


def test_a_box_with_velocity_round_trips_through_encode_and_decode(host, frame):
    """Head outputs made from the training targets of hand-chosen boxes decode to those boxes,
    velocities and class names."""
    gt = torch.tensor([[10.3, -7.9, -0.8, 4.5, 1.9, 1.6, 0.7], [-3.1, 12.2, -1.0, 0.7, 0.6, 1.8, -2.5]])
    vel = torch.tensor([[3.0, -1.5], [0.4, 0.2]])
    classes = torch.tensor([host.config.classes.index("car"), host.config.classes.index("pedestrian")])
    t = build_targets([gt], [classes], len(host.config.classes), host.grid, (32, 32), velocities=[vel])
    heat = torch.full((1, 4, 32, 32), -10.0)
    reg, vmap = torch.zeros(1, 8, 32 * 32), torch.zeros(1, 2, 32 * 32)
    for j in range(2):
        heat.view(1, 4, -1)[0, classes[j], t["index"][0, j]] = 10.0
        reg[0, :, t["index"][0, j]] = t["reg"][0, j]
        vmap[0, :, t["index"][0, j]] = t["vel"][0, j]
    out = {"heatmap": heat, "reg": reg.view(1, 8, 32, 32), "vel": vmap.view(1, 2, 32, 32)}
    (det,) = host.detections(out, {})
    order = np.argsort(det["boxes"].tensor[:, 0])[::-1]  # the car (x = 10.3) first
    assert np.allclose(det["boxes"].tensor[order], gt.numpy(), atol=1e-4)
    assert np.allclose(det["velocity"][order], vel.numpy(), atol=1e-6)
    assert det["names"][order].tolist() == ["car", "pedestrian"]
    assert det["scores"].shape == (2,) and det["velocity"].shape == (2, 2)
    assert t["vel_mask"][0, :2].all()
    unknown = build_targets([gt], [classes], 4, host.grid, (32, 32), velocities=[torch.full((2, 2), float("nan"))])
    assert not unknown["vel_mask"].any() and torch.equal(unknown["vel"], torch.zeros_like(unknown["vel"]))


def test_per_class_nms_radius():
    """Two peaks 1 m apart per class: a 4 m radius merges them, a 0.175 m radius keeps both."""
    grid = bfr.BevGrid(x_range=(0.0, 4.0), y_range=(0.0, 4.0), z_range=None, cell=0.5)
    heat = torch.full((1, 2, 8, 8), -10.0)
    heat[0, :, 3, 2] = 3.0
    heat[0, :, 3, 4] = 2.0
    out = {"heatmap": heat, "reg": torch.zeros(1, 8, 8, 8)}
    (det,) = decode(out, grid, nms_radius=[4.0, 0.175])
    assert sorted(det["labels"].tolist()) == [0, 1, 1]
    with pytest.raises(ValueError, match="2 classes"):
        decode(out, grid, nms_radius=[1.0])


def test_camera_and_lidar_paths_are_both_live(frame):
    """Black images or an empty cloud move the fused BEV map by a sizeable fraction, and the head's
    outputs (train-mode normalization: an untrained network's eval-mode statistics shrink activations)."""
    host = tiny_host(seed=3).train()

    def run(f):
        batch = host.preprocess([f])
        with torch.no_grad():
            return host.fuse(batch)[0], host(batch)

    (fused, out) = run(frame)
    for off in (zero_camera(frame), frame.replace(points=frame.points[:0])):
        fused_off, out_off = run(off)
        assert float((fused_off - fused).abs().mean()) > 0.05 * float(fused.abs().mean())
        assert not torch.equal(out_off["heatmap"], out["heatmap"]) and not torch.equal(out_off["vel"], out["vel"])


def test_velocity_augmentation_by_hand(frame):
    v = frame.labels["velocity"]
    rotated = transform_frame(frame, False, np.pi / 2, 1.0).labels["velocity"]
    assert np.allclose(rotated, np.stack([-v[:, 1], v[:, 0]], 1), equal_nan=True, atol=1e-12)
    flipped = transform_frame(frame, True, 0.0, 2.0).labels["velocity"]
    assert np.allclose(flipped, np.stack([2 * v[:, 0], -2 * v[:, 1]], 1), equal_nan=True)
    assert np.array_equal(frame.labels["velocity"], v, equal_nan=True)  # the input frame is untouched


def test_overfits_one_frame(frame):
    host = tiny_host(seed=1).train()
    batch = host.preprocess([frame])
    opt = torch.optim.AdamW(host.parameters(), lr=3e-3)
    losses = []
    for _ in range(12):
        loss, terms = host.loss(batch)
        assert set(terms) == {"heatmap", "reg", "vel"}
        opt.zero_grad()
        loss.backward()
        opt.step()
        losses.append(loss.item())
    assert losses[-1] < 0.6 * losses[0], losses
    # The router has learned non-uniform weights that still sum to one in every cell.
    with torch.no_grad():
        w = host.eval()(batch)["router_weights"]
    assert torch.allclose(w.sum(1), torch.ones_like(w[:, 0])) and float(w.std()) > 1e-3


def test_recipe_selectors_and_attach_identity(host, frame):
    batch = host.preprocess([frame])
    cfg = recipe_for_host(host, "cl")
    assert cfg.camera.boundary == "img_neck" and cfg.camera.channels == [16, 16]
    assert cfg.camera.residual_weight == 1.0  # the paper's MoME lambda_C
    (lidar,) = cfg.lidar
    assert lidar.boundary == "lidar_bev" and lidar.kind == "dense" and lidar.channels == 16
    assert lidar.grid.x_range == host.grid.x_range and lidar.grid.shape == host.grid.shape
    for sel in (cfg.camera.boundary, lidar.boundary, lidar.points):
        Selector.parse(sel).module(host)
    bare = host.predict(batch)
    repaired = bfr.attach(host, cfg)
    try:
        assert repaired.verify_identity(batch).ok and repaired.verify_identity(batch, method="loss").ok
        (got,), (want,) = repaired.predict(batch), bare
        assert len(want["scores"]) > 0
        for key in ("scores", "velocity", "names"):
            assert np.array_equal(got[key], want[key])
        assert np.array_equal(got["boxes"].tensor, want["boxes"].tensor)
        # rho: [normalized entropy, w_0] per cell of the router's grid.
        assert repaired.lidar_branches[0].module.rho.shape == (1, 2, 64, 64)
    finally:
        repaired.detach()


def test_both_camera_levels_reach_the_head(host, frame):
    """Unlike MoME's CPFPN level 1 (docs/reference-implementations.md, 'MoME: the second camera level'),
    a repair of either level moves predictions."""
    batch = host.preprocess([frame])
    base = host(batch)["heatmap"]
    for level in (0, 1):
        repaired = bfr.attach(host, recipe_for_host(host, "c"))
        try:
            with torch.no_grad():
                repaired.camera_branch.module.gammas[level].fill_(1.0)
            assert not torch.allclose(repaired(batch)["heatmap"], base, atol=1e-5), level
        finally:
            repaired.detach()


def test_repair_objective_trains_only_the_repair(frame):
    from bfr.training.repair import RepairObjective, build_optimizer

    host = tiny_host(seed=2).eval()
    before = fingerprint(host)
    repaired = bfr.attach(host, recipe_for_host(host, "cl")).train()
    objective = RepairObjective(repaired)
    opt = build_optimizer(repaired, weight_decay=0.0)
    start = [p.detach().clone() for p in repaired.trainable_parameters()]
    total, terms = objective(host.preprocess([frame]), torch.tensor([True]), torch.tensor([False]))
    assert torch.isfinite(total)
    assert {"det", "det/heatmap", "det/reg", "det/vel", "camera_residual"} <= set(terms)
    opt.zero_grad()
    total.backward()
    opt.step()
    assert all(p.grad is None for p in host.parameters())
    assert any(not torch.equal(a, p) for a, p in zip(start, repaired.trainable_parameters()))
    repaired.detach()
    assert fingerprint(host) == before


def test_save_load_gives_identical_predictions(host, frame, tmp_path):
    batch = host.preprocess([frame])
    save_host(host, tmp_path, seed=0)
    meta = json.loads((tmp_path / "host.json").read_text())
    assert meta["config"]["model"] == "mome" and meta["config"]["cameras"] == list(CAMERAS)
    loaded = load_host(tmp_path)
    assert isinstance(loaded, MoMEHost)
    a, b = host(batch), loaded(batch)
    assert all(torch.equal(a[k], b[k]) for k in a)
    (p,), (q,) = host.predict(batch), loaded.predict(batch)
    assert np.array_equal(p["boxes"].tensor, q["boxes"].tensor) and np.array_equal(p["velocity"], q["velocity"])


# ----- bfr train-host --model mome on a nuScenes-layout root ----------------------------------------
@pytest.fixture(scope="module")
def nuscenes_root(nuscenes_fixture_root, tmp_path_factory):
    """The fixture keyframe as a one-scene release (tables read by the real devkit), both splits."""
    pytest.importorskip("nuscenes.nuscenes")
    from test_data_nuscenes import FakeTables

    root = tmp_path_factory.mktemp("nuscenes_world")
    FakeTables(nuscenes_fixture_root).write(root)
    (root / "splits.json").write_text(json.dumps({"train": ["scene-0"], "val": ["scene-0"], "empty": []}))
    return root


def test_dataset_split_reads_the_splits_file(nuscenes_root, frame):
    ds = NuScenesDataset(nuscenes_root, split="train")
    assert ds.frame_ids == [frame.frame_id]
    with pytest.raises(ValueError, match="unknown nuScenes split 'dev'.*valid: empty, train, val"):
        NuScenesDataset(nuscenes_root, split="dev")
    with pytest.raises(ValueError, match="no scene of split 'empty'"):
        NuScenesDataset(nuscenes_root, split="empty")


def test_open_split_picks_the_reader_by_layout(nuscenes_root, kitti_fixture_root, tmp_path):
    from bfr.data.kitti import KittiDataset
    from bfr.data.layout import DataLayout, detect, open_split

    assert detect(nuscenes_root) == DataLayout("nuscenes", "v1.0-mini")
    assert detect(kitti_fixture_root) == DataLayout("kitti")
    assert isinstance(open_split(nuscenes_root, "val"), NuScenesDataset)
    assert isinstance(open_split(kitti_fixture_root, "val"), KittiDataset)
    for version in ("v1.0-mini", "v1.0-trainval"):
        (tmp_path / version).mkdir()
        (tmp_path / version / "sample.json").write_text("[]")
    with pytest.raises(ValueError, match=r"several nuScenes releases \['v1.0-mini', 'v1.0-trainval'\]"):
        open_split(tmp_path, "train")


def test_cli_trains_mome_on_a_nuscenes_root(nuscenes_root, tmp_path):
    from bfr.cli import main

    out = tmp_path / "run"
    rc = main(["train-host", "--model", "mome", "--data", str(nuscenes_root), "--epochs", "1", "--out", str(out),
               "--batch-size", "1", "--val-frames", "1", "--threads", "1", "--warmup-steps", "1",
               "--host-config", json.dumps(TINY)])
    assert rc == 0
    host = load_host(out / "epoch_001")
    assert isinstance(host, MoMEHost) and host.grid.shape == (64, 64)
    state = json.loads((out / "epoch_001" / "state.json").read_text())
    val = state["history"][-1]["val"]
    assert set(val) == {"loss", "heatmap", "reg", "vel", "mean_ap", "nd_score"} and np.isfinite(val["loss"])
    assert 0.0 <= val["mean_ap"] <= 1.0 and 0.0 <= val["nd_score"] <= 1.0


def test_host_scoring_gives_the_devkit_metrics_of_a_nuscenes_host(tmp_path):
    """evaluate_host on a nuScenes host: the ground truth as detections scores mAP 1 (analytic), an
    empty point cloud (the LiDAR ablation; this host keeps only boxes holding a point) scores 0."""
    from _nuscenes_host import GroundTruthHost, tiny_world

    from bfr.eval.hosts import evaluate_host

    from bfr.data.layout import open_split

    ds = open_split(tiny_world(tmp_path / "w", n_val=1), "val")
    frames = [ds[i] for i in range(len(ds))]
    exact = evaluate_host(GroundTruthHost(jitter=0.0), frames, progress=False)
    assert exact["mean_ap"] == pytest.approx(1.0, abs=1e-6) and exact["car_AP"] == pytest.approx(1.0, abs=1e-6)
    blind = evaluate_host(GroundTruthHost(jitter=0.0), frames, progress=False, ablation="lidar_zeroed")
    assert blind["mean_ap"] == 0.0
    moved = evaluate_host(GroundTruthHost(jitter=1.5), frames, progress=False)
    assert moved["mean_ap"] < exact["mean_ap"]


def test_mome_recipe_is_half_as_wide_as_its_boundaries():
    """MoMEHost's repairs are sized to its 32-channel boundaries (MOME_REPAIR_WIDTH = 0.5), not the
    256-channel defaults: BFR-CL stays under a tenth of the host's parameters."""
    full = MoMEHost(HostConfig.for_model("mome"))
    cfg = recipe_for_host(full, "cl")
    assert cfg.camera.bottleneck == full.config.fpn_channels // 2
    assert cfg.lidar[0].candidate_hidden == full.config.pillar_channels // 2
    repaired = bfr.attach(MoMEHost(HostConfig.for_model("mome")), cfg)
    trainable = sum(p.numel() for p in repaired.parameters() if p.requires_grad)
    assert trainable < 0.1 * sum(p.numel() for p in full.parameters())


def test_train_host_takes_a_frame_source(frame, tmp_path):
    """Frames given directly (here the keyframe twice, batch 2, augmented) replace the splits of --data."""
    from bfr.training.host import HostTrainConfig, train_host

    cfg = HostTrainConfig(data="(frames given)", model="mome", epochs=1, out=str(tmp_path), batch_size=2,
                          val_frames=1, warmup_steps=1, threads=1, host=TINY)
    host = train_host(cfg, train_set=[frame, frame], val_set=[frame])
    assert isinstance(host, MoMEHost)
    state = json.loads((tmp_path / "epoch_001" / "state.json").read_text())
    assert state["step"] == 1 and np.isfinite(state["history"][0]["val"]["loss"])


def test_cli_repairs_mome_on_a_nuscenes_root(nuscenes_root, tmp_path):
    """``bfr repair`` (BFR-CL, the host's recipe) runs on corrupted six-view frames of a nuScenes root;
    the saved repair loads back onto the host."""
    from bfr.cli import main

    save_host(tiny_host(seed=4).eval(), tmp_path / "host")
    rc = main(["repair", "--host", str(tmp_path / "host"), "--data", str(nuscenes_root), "--split", "train",
               "--variant", "cl", "--epochs", "1", "--batch-size", "1", "--threads", "1", "--max-steps", "1",
               "--out", str(tmp_path / "repair")])
    assert rc == 0
    repaired = bfr.load_repair(load_host(tmp_path / "host"), tmp_path / "repair" / "epoch_001")
    assert repaired.config.camera.residual_weight == 1.0 and repaired.config.lidar[0].boundary == "lidar_bev"


def test_the_loss_supervises_every_object_of_a_crowded_frame(host, frame):
    """A 360-degree frame can hold more than the KITTI hosts' 64 objects: 100 boxes on the grid all
    become heatmap centres of the loss."""
    from bfr.models.heads import head_loss

    xs, ys = np.meshgrid(np.linspace(-22, 22, 10), np.linspace(-22, 22, 10))
    boxes = np.stack([xs.ravel(), ys.ravel(), np.full(100, -1.0), np.full(100, 4.0), np.full(100, 1.8),
                      np.full(100, 1.5), np.zeros(100)], 1)
    labels = {"name": np.array(["car"] * 100), "velocity": np.zeros((100, 2))}
    batch = host.preprocess([frame.replace(boxes=Boxes3D(boxes), labels=labels)])
    with torch.no_grad():
        out = host(batch)
        _, terms = host.loss(batch)
        gt = batch["gt"]
        for n, same in ((500, True), (64, False)):
            t = build_targets(gt["boxes"], gt["classes"], 4, host.grid, (32, 32), n, velocities=gt["velocity"])
            assert torch.equal(head_loss(out, t)["heatmap"], terms["heatmap"]) == same
            assert int(t["mask"].sum()) == min(n, 100)


def test_repair_training_draws_the_lidar_corruptions_of_the_datasets_suite(nuscenes_root, kitti_fixture_root):
    """A nuScenes root trains on the nuscenes-c LiDAR entries (FOV loss and motion compensation are
    nuScenes-C corruptions, not KITTI-C ones); a KITTI root on the kitti-c ones (paper §4.1)."""
    from bfr.training.corrupted import training_lidar_names

    nusc, kitti = training_lidar_names(str(nuscenes_root)), training_lidar_names(str(kitti_fixture_root))
    assert {"fov_lost", "motion_compensation"} <= set(nusc) and not {"fov_lost", "motion_compensation"} & set(kitti)
    assert {"density", "cutout", "crosstalk", "gaussian_l", "uniform_l", "impulse_l"} <= set(nusc) & set(kitti)


def test_diagnose_reads_a_nuscenes_root_at_the_table_settings(nuscenes_root, tmp_path, capsys):
    """``bfr diagnose`` on six-view frames of a nuScenes root: an identity BFR-CL leaves every boundary
    exactly unchanged; a BFR-C residual that is a constant per channel is an offset (cos 1, mean share 1)
    in every view; nuscenes-r runs each failure at its Table 3 setting and groups them as one family."""
    from bfr.bench.paper import NUSCENES_R_TABLE3
    from bfr.cli import main

    host_dir = tmp_path / "host"
    save_host(tiny_host(seed=5).eval(), host_dir)
    bfr.attach(load_host(host_dir), recipe_for_host(load_host(host_dir), "cl")).save_repair(tmp_path / "identity")
    offset = bfr.attach(load_host(host_dir), recipe_for_host(load_host(host_dir), "cl"))
    with torch.no_grad():
        for residual, gamma in zip(offset.camera_branch.module.residuals, offset.camera_branch.module.gammas):
            residual.restore.weight.zero_()
            residual.restore.bias.copy_(torch.linspace(-1, 1, residual.restore.bias.numel()))
            gamma.fill_(0.5)
        offset.lidar_branches[0].module.gamma.fill_(0.5)
    offset.save_repair(tmp_path / "offset")
    failures = ["beam_reduction", "camera_view_drop"]
    argv = ["diagnose", "--host", str(host_dir), "--repair", f"ident={tmp_path / 'identity'}", "--repair",
            f"offset={tmp_path / 'offset'}", "--data", str(nuscenes_root), "--split", "val", "--suite",
            "nuscenes-r", "--names", ",".join(failures), "--out", str(tmp_path / "diag"), "--threads", "1"]
    assert main(argv) == 0
    result = json.loads((tmp_path / "diag" / "diagnose.json").read_text())
    assert "beam_reduction 1, camera_view_drop 6" in capsys.readouterr().out
    assert result["severities"] == {c: NUSCENES_R_TABLE3[c][0] for c in failures} and result["frames"] == 1
    ident, off = result["repairs"]["ident"], result["repairs"]["offset"]
    assert set(ident["boundaries"]) == {"camera/L0", "camera/L1", "lidar_0"}
    for b in ident["boundaries"].values():
        assert b["clean"]["ratio_clean"] == 0.0 and all(s["ratio"] == 0.0 for s in b["corruptions"].values())
    for key in ("camera/L0", "camera/L1"):
        b = off["boundaries"][key]
        assert b["clean"]["mean_share_clean"] == pytest.approx(1.0)
        assert b["corruptions"]["beam_reduction"]["cos_offset"] == pytest.approx(1.0)
        assert b["corruptions"]["beam_reduction"]["shift"] == 0.0  # a LiDAR failure leaves the images
    assert off["boundaries"]["camera/L0"]["corruptions"]["camera_view_drop"]["shift"] > 0
    routing = off["routing"]["lidar_0"]
    assert routing["sources"] == ["anchor", "adapter", "point", "range"]
    assert sum(routing["cells"]["clean"]["weights"]) == pytest.approx(1.0)
    # camera_view_drop leaves the cloud: only beam reduction is in the LiDAR family.
    assert routing["families"] == {"Failures": {"corruptions": ["beam_reduction"],
                                                "auroc": routing["cells"]["beam_reduction"]["auroc"]}}

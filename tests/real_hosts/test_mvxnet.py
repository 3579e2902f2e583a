"""BFR-C on mmdetection3d's own MVX-Net (``DynamicMVXFasterRCNN``), built from the KITTI config that mmdet3d 1.4.0
ships (``mvxnet_fpn_dv_second_secfpn_8xb2-80e_kitti-3d-3class.py``) with the model's own random initialisation,
on a CPU: ``recipe("mvxnet", "c")`` attaches with an identity certificate, one ``model.loss`` step trains the
repair and nothing of the host, and the saved repair loads back with the same outputs.

MVX-Net runs with mmcv's compiled CPU kernels (dynamic voxelisation in the data preprocessor, ``nms_rotated``
in ``predict``), except ``DynamicScatter``'s, which mmcv has for CUDA only: ``_mmcv_cpu.scatter_on_cpu`` supplies
that one kernel in pure torch. Run with ``make test-real-hosts`` (docs/real-host-mvxnet.md).
"""
from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import torch

pytest.importorskip("mmdet3d", reason="MVX-Net needs the real-hosts environment: make test-real-hosts")

import bfr  # noqa: E402
from bfr.sparse import spconv_cpu_backward  # noqa: E402

from _mmcv_cpu import scatter_on_cpu  # noqa: E402

CONFIG = "mvxnet/mvxnet_fpn_dv_second_secfpn_8xb2-80e_kitti-3d-3class.py"
#: Synthetic image size (KITTI's 375 x 1242 at about half scale; the preprocessor pads it to 192 x 640).
IMAGE = (192, 624)


def build_mvxnet() -> torch.nn.Module:
    """MVX-Net from the config file inside the installed mmdet3d package, initialised by its own ``init_weights``."""
    import mmdet3d
    from mmengine.config import Config
    from mmengine.registry import init_default_scope

    from mmdet3d.registry import MODELS

    cfg = Config.fromfile(Path(mmdet3d.__file__).parent / ".mim" / "configs" / CONFIG)
    init_default_scope("mmdet3d")
    torch.manual_seed(0)
    model = MODELS.build(cfg.model)
    model.init_weights()
    return model.eval()


def synthetic_scene(seed: int = 0) -> dict:
    """One KITTI-like frame in mmdet3d's input format (``inputs`` with ``points`` and ``img``, ``data_samples``
    with the LiDAR-to-image projection and three labelled boxes): a ground plane and a car, a pedestrian and a
    cyclist filled with points, seen by a pinhole camera at KITTI's focal length and mounting."""
    from mmengine.structures import InstanceData

    from mmdet3d.structures import Det3DDataSample, LiDARInstance3DBoxes

    g = torch.Generator().manual_seed(seed)
    n = 3000
    ground = torch.stack([torch.rand(n, generator=g) * 55 + 3, torch.rand(n, generator=g) * 50 - 25,
                          -1.7 + 0.02 * torch.randn(n, generator=g)], 1)
    # (x, y, z of the bottom centre, dx, dy, dz, yaw) in the LiDAR frame; labels Pedestrian 0, Cyclist 1, Car 2
    boxes = torch.tensor([[15.0, 2.0, -1.7, 3.9, 1.6, 1.56, 0.3], [10.0, -4.0, -1.7, 0.8, 0.6, 1.73, 0.0],
                          [20.0, 5.0, -1.7, 1.76, 0.6, 1.73, 1.2]])
    inside = []
    for b in boxes:
        local = (torch.rand(400, 3, generator=g) - 0.5) * b[3:6]
        c, s = torch.cos(b[6]), torch.sin(b[6])
        xy = torch.stack([c * local[:, 0] - s * local[:, 1], s * local[:, 0] + c * local[:, 1]], 1) + b[:2]
        inside.append(torch.cat([xy, local[:, 2:] + b[2] + b[5] / 2], 1))
    xyz = torch.cat([ground, *inside])
    points = torch.cat([xyz, torch.rand(len(xyz), 1, generator=g)], 1)
    h, w = IMAGE
    image = torch.rand(3, h, w, generator=g) * 255
    f = 721.5377 * w / 1242
    intrinsics = np.array([[f, 0, w / 2, 0], [0, f, h / 2, 0], [0, 0, 1, 0], [0, 0, 0, 1]])
    lidar_to_camera = np.array([[0, -1, 0, 0], [0, 0, -1, -0.08], [1, 0, 0, -0.27], [0, 0, 0, 1.0]])
    sample = Det3DDataSample(metainfo=dict(lidar2img=intrinsics @ lidar_to_camera, img_shape=(h, w), ori_shape=(h, w),
                                           scale_factor=np.array([1.0, 1.0]), box_type_3d=LiDARInstance3DBoxes))
    gt = InstanceData()
    gt.bboxes_3d = LiDARInstance3DBoxes(boxes)
    gt.labels_3d = torch.tensor([2, 0, 1])
    sample.gt_instances_3d = gt
    return dict(inputs=dict(points=[points], img=[image]), data_samples=[sample])


@pytest.fixture(scope="module")
def mvxnet_frame():
    """``(host, inputs, data_samples)``: the host and one preprocessed frame (dynamic voxels, padded image)."""
    spconv_cpu_backward()
    host = build_mvxnet()
    with torch.no_grad():
        data = host.data_preprocessor(synthetic_scene(), False)
    with scatter_on_cpu():
        yield host, data["inputs"], data["data_samples"]


@pytest.fixture(scope="module")
def mvxnet(mvxnet_frame, calibrate_norms):
    """The host with the norm statistics of the frame (``calibrate_norms``), and the frame."""
    host, inputs, samples = mvxnet_frame
    calibrate_norms(host, lambda model: model.extract_feat(inputs, [s.metainfo for s in samples]))
    return host, inputs, samples


def total_loss(model, inputs, samples) -> torch.Tensor:
    """The scalar mmengine trains on: ``parse_losses`` of ``model.loss``'s dict."""
    loss, _ = model.parse_losses(model.loss(inputs, samples))
    return loss


def test_the_host_is_the_real_mvxnet(mvxnet):
    host, inputs, samples = mvxnet
    assert type(host).__name__ == "DynamicMVXFasterRCNN" and type(host).__module__.startswith("mmdet3d.")
    assert type(host.img_neck).__module__.startswith("mmdet.") and host.img_neck.num_outs == 5
    assert type(host.pts_voxel_encoder.fusion_layer).__name__ == "PointFusion"
    assert sum(p.numel() for p in host.parameters()) > 30_000_000
    with torch.no_grad():
        levels = host.extract_img_feat(inputs["imgs"], [s.metainfo for s in samples])
    assert [tuple(x.shape[1:]) for x in levels] == [(256, 48, 160), (256, 24, 80), (256, 12, 40), (256, 6, 20),
                                                    (256, 3, 10)]
    # boxes survive the score threshold and rotated NMS, so the certificate on "predict" compares real boxes
    with torch.no_grad():
        (predicted,) = host(inputs, samples, "predict")
    assert len(predicted.pred_instances_3d.scores_3d) > 0


def test_bfr_c_on_mvxnet(mvxnet, training_step, round_trip):
    host, inputs, samples = mvxnet
    config = bfr.recipe("mvxnet", "c")
    # the certificate on what the detector predicts (boxes after rotated NMS), then on what it trains on
    repaired = bfr.attach(host, config, check_identity=(inputs, samples, "predict"))
    assert repaired.verify_identity(inputs, samples, "loss").ok
    assert [b.config.boundary for b in repaired.branches] == ["img_neck"]
    trainable, total = repaired.parameter_counts()
    assert 0 < trainable < 0.05 * total
    repaired.print_trainable_parameters()

    loss = training_step(repaired, lambda model: total_loss(model, inputs, samples))
    assert loss > 0
    loaded = round_trip(repaired, lambda model: model(inputs, samples, "loss"))
    with torch.no_grad():
        predicted = loaded(inputs, samples, "predict")
    assert len(predicted) == 1 and hasattr(predicted[0].pred_instances_3d, "bboxes_3d")
    loaded.detach()


def test_no_lidar_recipe_for_mvxnet():
    """The paper repairs MVX-Net's camera boundary only (Table 5)."""
    with pytest.raises(ValueError, match="no LiDAR boundary"):
        bfr.recipe("mvxnet", "l")


def test_the_pure_torch_scatter_matches_a_loop():
    """The supplied kernels against a per-voxel loop: values, order, dropped points and the gradients of
    max (to the first point holding it) and mean."""
    from mmcv.ops import DynamicScatter

    g = torch.Generator().manual_seed(0)
    coors = torch.randint(0, 3, (60, 3), generator=g, dtype=torch.int32)
    coors[::7] = -1
    coors[5, 1] = -1
    feats = torch.randint(-4, 4, (60, 5), generator=g).double()  # small integers: ties for max
    for mode in ("max", "mean"):
        with scatter_on_cpu():
            x = feats.clone().requires_grad_(True)
            out, out_coors = DynamicScatter([1, 1, 1], [0, 0, 0, 3, 3, 3], mode == "mean").forward_single(x, coors)
            weights = torch.randn(out.shape, generator=g, dtype=torch.double)
            (out * weights).sum().backward()
        keep = (coors >= 0).all(1)
        expected_coors = torch.unique(coors[keep], dim=0)
        assert torch.equal(out_coors, expected_coors)
        grad = torch.zeros_like(feats)
        for v, c in enumerate(expected_coors):
            rows = torch.nonzero(keep & (coors == c).all(1)).flatten()
            if mode == "mean":
                assert torch.allclose(out[v], feats[rows].mean(0))
                grad[rows] += weights[v] / len(rows)
            else:
                best, at = feats[rows].max(0)
                assert torch.equal(out[v], best)
                first = torch.stack([rows[(feats[rows, k] == best[k]).nonzero()[0, 0]] for k in range(feats.shape[1])])
                grad[first, torch.arange(feats.shape[1])] += weights[v]
        assert torch.allclose(grad, x.grad), mode

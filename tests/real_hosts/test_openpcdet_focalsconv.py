"""BFR-C, BFR-L and BFR-CL on OpenPCDet's own Focals Conv-F (``VoxelBackBone8xFocal`` with ``USE_IMG: True``), on a
CPU, against a checkout of OpenPCDet named by ``OPENPCDET_ROOT``::

    OPENPCDET_ROOT=/path/to/OpenPCDet make test-openpcdet

The host is Voxel R-CNN's first stage as ``tools/cfgs/kitti_models/voxel_rcnn_car_focal_multimodal.yaml`` builds
it (``MeanVFE`` -> ``VoxelBackBone8xFocal`` -> ``HeightCompression`` -> ``BaseBEVBackbone`` -> ``AnchorHeadSingle``,
the module names of OpenPCDet's ``Detector3DTemplate``) with random weights; its second stage (``VoxelRCNNHead``)
pools with CUDA kernels only. The input is the real KITTI frame 000008 of ``tests/data`` (17,238 points, six
cars), voxelised by spconv's ``PointToVoxel`` as OpenPCDet's ``VoxelGeneratorWrapper`` does.

OpenPCDet is not installable from a package registry and its code is not copied here: the test imports the
checkout's files, and ``openpcdet_on_cpu`` neutralises what ties them to CUDA, each shim naming the upstream
code it stands in for. Nothing of the host's classes is changed. ``make test`` does not collect tests/real_hosts and
``make test-real-hosts`` deselects this file (marker ``openpcdet``); without ``OPENPCDET_ROOT`` it skips.
docs/real-host-focalsconv.md has the steps.
"""
from __future__ import annotations

import contextlib
import os
import sys
import types
from pathlib import Path
from typing import Iterator

import numpy as np
import pytest
import torch
from torch import nn

import bfr
from bfr.sparse import spconv_cpu_backward

from _world import KITTI_FIXTURES

ROOT = os.environ.get("OPENPCDET_ROOT")
CONFIG = "tools/cfgs/kitti_models/voxel_rcnn_car_focal_multimodal.yaml"

pytestmark = [
    pytest.mark.openpcdet,
    pytest.mark.skipif(not ROOT, reason="set OPENPCDET_ROOT to an OpenPCDet checkout (make test-openpcdet)"),
]

#: Packages imported as plain namespaces, without their ``__init__``: ``pcdet/__init__.py`` imports
#: ``pcdet/version.py``, which only OpenPCDet's ``setup.py develop`` writes, and the model packages'
#: ``__init__``s import every model and with them every compiled CUDA extension.
PACKAGES = ("pcdet", "pcdet.models", "pcdet.models.backbones_3d", "pcdet.models.backbones_3d.vfe",
            "pcdet.models.backbones_2d", "pcdet.models.backbones_2d.map_to_bev", "pcdet.models.dense_heads")
#: Compiled extensions that the modules used here import but whose kernels this host never calls on its
#: path (``iou3d_nms_cuda``: NMS and 3D IoU, used by the second stage and by ``MATCH_HEIGHT: True``) or calls
#: through the one function replaced below (``roiaware_pool3d_cuda.points_in_boxes_gpu``).
EXTENSIONS = ("pcdet.ops.roiaware_pool3d.roiaware_pool3d_cuda", "pcdet.ops.iou3d_nms.iou3d_nms_cuda")


def points_in_boxes(points: torch.Tensor, boxes: torch.Tensor) -> torch.Tensor:
    """``pcdet.ops.roiaware_pool3d.roiaware_pool3d_utils.points_in_boxes_gpu`` in torch: (B, M, 3) points and
    (B, T, 7) boxes ``[x, y, z, dx, dy, dz, heading]`` (z the box centre) -> (B, M) index of the first box
    holding each point, -1 for none; the test of the CUDA kernel ``check_pt_in_box3d``
    (``pcdet/ops/roiaware_pool3d/src/roiaware_pool3d_kernel.cu``)."""
    d = points[:, :, None, :] - boxes[:, None, :, :3]
    cos, sin = torch.cos(-boxes[..., 6])[:, None], torch.sin(-boxes[..., 6])[:, None]
    local_x = d[..., 0] * cos - d[..., 1] * sin
    local_y = d[..., 0] * sin + d[..., 1] * cos
    size = boxes[:, None, :, 3:6]
    margin = 1e-5  # the kernel's MARGIN
    inside = ((d[..., 2].abs() <= size[..., 2] / 2) & (local_x.abs() < size[..., 0] / 2 + margin)
              & (local_y.abs() < size[..., 1] / 2 + margin))
    first = torch.where(inside, torch.arange(boxes.shape[1], device=points.device), boxes.shape[1]).amin(-1)
    return torch.where(first < boxes.shape[1], first, -1).int()


@contextlib.contextmanager
def openpcdet_on_cpu(root: Path) -> Iterator[None]:
    """Import and run the checkout's Focals Conv-F on a torch without CUDA (every change is undone on exit)."""
    mp = pytest.MonkeyPatch()
    before = set(sys.modules)
    try:
        for name in PACKAGES:
            package = types.ModuleType(name)
            package.__path__ = [str(root.joinpath(*name.split(".")))]
            mp.setitem(sys.modules, name, package)
        for name in EXTENSIONS:
            mp.setitem(sys.modules, name, types.ModuleType(name))
        # pcdet/utils/common_utils.py imports SharedArray at the top for its shared-memory dataset loading.
        mp.setitem(sys.modules, "SharedArray", types.ModuleType("SharedArray"))
        # The torchvision wheel that pairs with torch 2.13 is a CUDA build: its kernels fail to load here, and
        # torchvision/_meta_registrations.py then registers fake kernels for nms / qnms, which must exist.
        for op in ("nms", "qnms"):
            with contextlib.suppress(RuntimeError):  # declared already (by torchvision's kernels or an earlier run)
                torch.library.define(f"torchvision::{op}",
                                     "(Tensor dets, Tensor scores, float iou_threshold) -> Tensor")
        # .cuda() as a no-op: FocalSparseConv.__init__ moves its constant tensors with Tensor.cuda(), and
        # SemanticSeg/sem_deeplabv3.py SegTemplate.get_model / SegTemplate.forward call model.cuda() / images.cuda().
        mp.setattr(torch.Tensor, "cuda", lambda self, *args, **kwargs: self)
        mp.setattr(nn.Module, "cuda", lambda self, *args, **kwargs: self)
        from pcdet.models.backbones_3d.focal_sparse_conv import focal_sparse_conv

        mp.setattr(focal_sparse_conv, "points_in_boxes_gpu", points_in_boxes)
        yield
    finally:
        mp.undo()
        for name in set(sys.modules) - before:
            if name == "pcdet" or name.startswith("pcdet."):
                del sys.modules[name]


class VoxelRCNNFirstStage(nn.Module):
    """Voxel R-CNN's modules up to its RPN, built as ``Detector3DTemplate.build_networks`` builds them, under the
    same attribute names; ``forward`` runs them on a batch dict, ``loss`` adds the RPN's and the backbone's losses
    as ``VoxelRCNN.get_training_loss`` does (without the second stage's)."""

    def __init__(self, cfg) -> None:
        super().__init__()
        from pcdet.models.backbones_2d.base_bev_backbone import BaseBEVBackbone
        from pcdet.models.backbones_2d.map_to_bev.height_compression import HeightCompression
        from pcdet.models.backbones_3d.spconv_backbone_focal import VoxelBackBone8xFocal
        from pcdet.models.backbones_3d.vfe.mean_vfe import MeanVFE
        from pcdet.models.dense_heads.anchor_head_single import AnchorHeadSingle

        processor = {p.NAME: p for p in cfg.DATA_CONFIG.DATA_PROCESSOR}["transform_points_to_voxels"]
        self.point_cloud_range = np.array(cfg.DATA_CONFIG.POINT_CLOUD_RANGE, dtype=np.float32)
        self.voxel_size = np.array(processor.VOXEL_SIZE, dtype=np.float32)
        self.max_points_per_voxel = processor.MAX_POINTS_PER_VOXEL
        self.max_voxels = processor.MAX_NUMBER_OF_VOXELS["test"]
        extent = self.point_cloud_range[3:] - self.point_cloud_range[:3]
        grid_size = np.round(extent / self.voxel_size).astype(np.int64)
        geometry = dict(grid_size=grid_size, voxel_size=self.voxel_size, point_cloud_range=self.point_cloud_range)
        model = cfg.MODEL
        self.vfe = MeanVFE(model.VFE, num_point_features=4, **geometry)
        self.backbone_3d = VoxelBackBone8xFocal(model.BACKBONE_3D, input_channels=self.vfe.get_output_feature_dim(),
                                                **geometry)
        self.map_to_bev_module = HeightCompression(model.MAP_TO_BEV, grid_size=grid_size)
        self.backbone_2d = BaseBEVBackbone(model.BACKBONE_2D, input_channels=self.map_to_bev_module.num_bev_features)
        self.dense_head = AnchorHeadSingle(model.DENSE_HEAD, input_channels=self.backbone_2d.num_bev_features,
                                           num_class=len(cfg.CLASS_NAMES), class_names=cfg.CLASS_NAMES,
                                           predict_boxes_when_training=True, **geometry)

    def forward(self, batch_dict: dict) -> dict:
        for module in (self.vfe, self.backbone_3d, self.map_to_bev_module, self.backbone_2d, self.dense_head):
            batch_dict = module(batch_dict)
        return batch_dict

    def loss(self, batch_dict: dict) -> torch.Tensor:
        self(batch_dict)
        loss_rpn, tb = self.dense_head.get_loss()
        loss_backbone, _ = self.backbone_3d.get_loss(tb)
        return loss_rpn + loss_backbone


def load_config(root: Path):
    """The Focals Conv-F KITTI config through OpenPCDet's own loader (its ``_BASE_CONFIG_`` paths are relative
    to ``tools/``), without the COCO-pretrained DeepLabV3 checkpoint it would download (``IMG_PRETRAIN``)."""
    from easydict import EasyDict

    from pcdet.config import cfg_from_yaml_file

    cwd = os.getcwd()
    os.chdir(root / "tools")
    try:
        cfg = cfg_from_yaml_file(str(root / CONFIG), EasyDict())
    finally:
        os.chdir(cwd)
    cfg.MODEL.BACKBONE_3D.IMG_PRETRAIN = None
    return cfg


def kitti_batch(host: VoxelRCNNFirstStage, frame_id: str = "000008") -> dict:
    """One KITTI frame as OpenPCDet's ``KittiDataset`` + ``collate_batch`` hand it to the model: points in the
    range, voxels (``spconv.pytorch.utils.PointToVoxel``), the image in [0, 1], the ``Calibration`` and the cars
    as LiDAR boxes with their class index."""
    from PIL import Image
    from spconv.pytorch.utils import PointToVoxel

    from pcdet.utils import box_utils, calibration_kitti, common_utils, object3d_kitti

    split = KITTI_FIXTURES / "training"
    calib = calibration_kitti.Calibration(split / "calib" / f"{frame_id}.txt")
    objects = [o for o in object3d_kitti.get_objects_from_label(split / "label_2" / f"{frame_id}.txt")
               if o.cls_type == "Car"]
    camera_boxes = np.array([[*o.loc, o.l, o.h, o.w, o.ry] for o in objects], dtype=np.float32)
    boxes = box_utils.boxes3d_kitti_camera_to_lidar(camera_boxes, calib)
    points = np.fromfile(split / "velodyne" / f"{frame_id}.bin", dtype=np.float32).reshape(-1, 4)
    points = points[common_utils.mask_points_by_range(points, host.point_cloud_range)]
    image = np.asarray(Image.open(split / "image_2" / f"{frame_id}.png").convert("RGB"), dtype=np.float32) / 255.0
    voxelise = PointToVoxel(vsize_xyz=host.voxel_size.tolist(), coors_range_xyz=host.point_cloud_range.tolist(),
                            num_point_features=4, max_num_voxels=host.max_voxels,
                            max_num_points_per_voxel=host.max_points_per_voxel)
    voxels, coords, counts = voxelise(torch.from_numpy(points))
    return {
        "batch_size": 1,
        "points": torch.from_numpy(np.pad(points, ((0, 0), (1, 0)))),
        "voxels": voxels,
        "voxel_coords": torch.nn.functional.pad(coords, (1, 0)).float(),
        "voxel_num_points": counts,
        "images": torch.from_numpy(image).permute(2, 0, 1)[None].contiguous(),
        "calib": [calib],
        "image_shape": np.array([image.shape[:2]]),
        "gt_boxes": torch.from_numpy(np.concatenate([boxes, np.ones((len(boxes), 1))], 1)[None]).float(),
    }


@pytest.fixture(scope="module")
def focalsconv_frame():
    """``(host, batch)``: the first stage of Focals Conv-F with random weights and the KITTI frame."""
    root = Path(ROOT).resolve()
    if not (root / CONFIG).is_file():
        pytest.fail(f"OPENPCDET_ROOT={ROOT}: no {CONFIG} there (expected a checkout of open-mmlab/OpenPCDet)")
    with openpcdet_on_cpu(root):
        spconv_cpu_backward()
        torch.manual_seed(0)
        host = VoxelRCNNFirstStage(load_config(root)).eval()
        yield host, kitti_batch(host)


@pytest.fixture(scope="module")
def focalsconv(focalsconv_frame, calibrate_norms):
    """The host with the norm statistics of the frame (``calibrate_norms``), and the frame."""
    host, batch = focalsconv_frame
    calibrate_norms(host, lambda model: model(dict(batch)))
    return host, batch


def test_the_host_is_openpcdet_focals_conv_f(focalsconv):
    host, batch = focalsconv
    backbone = host.backbone_3d
    assert type(backbone).__module__ == "pcdet.models.backbones_3d.spconv_backbone_focal" and backbone.use_img
    assert sum(p.numel() for p in backbone.parameters()) > 40_000_000  # DeepLabV3-ResNet50 included
    with torch.no_grad():
        out = host(dict(batch))
    # the stages the recipe repairs return (SparseConvTensor, batch_dict, loss), upstream's SparseSequentialBatchdict
    seen = {}
    hooks = [getattr(backbone, n).register_forward_hook(lambda m, a, o, n=n: seen.setdefault(n, o))
             for n in ("conv3", "conv4")]
    with torch.no_grad():
        host(dict(batch))
    for h in hooks:
        h.remove()
    assert all(isinstance(o, tuple) and len(o) == 3 and bfr.sparse.is_sparse(o[0]) for o in seen.values())
    assert seen["conv3"][0].features.shape[1] == seen["conv4"][0].features.shape[1] == 64
    assert out["batch_box_preds"].shape[-1] == 7


def test_points_in_boxes_matches_the_kernels_rule():
    boxes = torch.tensor([[[0.0, 0.0, 0.0, 4.0, 2.0, 2.0, 0.0], [10.0, 0.0, 0.0, 4.0, 2.0, 2.0, np.pi / 2]]])
    points = torch.tensor([[[1.9, 0.9, 0.9], [2.1, 0.0, 0.0], [10.0, 1.9, 0.0], [10.0, 0.0, 1.1],
                            [1.0, 1.0, 0.0], [1.0, 1.01, 0.0]]])
    # on a side face counts as inside (the kernel's margin), above the top face or past a side does not
    assert points_in_boxes(points, boxes).tolist() == [[0, -1, 1, -1, 0, -1]]


@pytest.mark.parametrize("variant", ["c", "l", "cl"])
def test_bfr_on_focals_conv_f(focalsconv, variant, training_step, round_trip):
    host, batch = focalsconv
    repaired = bfr.attach(host, bfr.recipe("focalsconv", variant), check_identity=batch)
    expected = (["backbone_3d.semseg['layer1_feat2d']"] if "c" in variant else []) + (
        ["backbone_3d.conv3[0]", "backbone_3d.conv4[0]"] if "l" in variant else [])
    assert [b.config.boundary for b in repaired.branches] == expected
    repaired.print_trainable_parameters()
    training_step(repaired, lambda model: model.loss(dict(batch)))
    loaded = round_trip(repaired, lambda model: model(dict(batch)))
    loaded.detach()

"""Reference camera-LiDAR fusion hosts in pure PyTorch (trained by ``bfr train-host``, ``bfr.training.host``).

* ``PointFusionHost`` — MVX-Net analogue: FPN levels sampled at calibrated point projections,
  fused per point, pillars (sparse) -> BEV backbone -> CenterPoint head.
* ``BEVFusionHost`` — BEVFusion / MoME analogue: camera levels lifted to BEV, LiDAR BEV, dense fusion.
* ``MoMEHost`` — MoME analogue for nuScenes-convention frames: six views lifted to BEV, LiDAR BEV,
  camera / LiDAR / joint experts mixed by a per-cell router, CenterPoint head with velocity.
* ``save_host`` / ``load_host`` — safetensors + JSON checkpoints.
"""
# Every host module, in the order ``HOSTS`` lists the hosts: each class registers itself
# (``bfr.models.registry``), so the table is complete once this package is imported.
from bfr.models.base import FusionHost, HostConfig
from bfr.models.pointfusion import PointFusionHost  # noqa: I001
from bfr.models.bevfusion import BEVFusionHost
from bfr.models.mome import MoMEHost
from bfr.models.checkpoint import build_host, load_host, save_host
from bfr.models.registry import HOSTS

__all__ = ["BEVFusionHost", "FusionHost", "HOSTS", "HostConfig", "MoMEHost", "PointFusionHost",
           "build_host", "load_host", "save_host"]

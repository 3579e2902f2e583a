"""Reference camera-LiDAR fusion hosts in pure PyTorch (trained by ``bfr train-host``, ``bfr.training.host``).

* ``PointFusionHost`` — MVX-Net analogue: FPN levels sampled at calibrated point projections,
  fused per point, pillars (sparse) -> BEV backbone -> CenterPoint head.
* ``BEVFusionHost`` — BEVFusion / MoME analogue: camera levels lifted to BEV, LiDAR BEV, dense fusion.
* ``MoMEHost`` — MoME analogue for nuScenes-convention frames: six views lifted to BEV, LiDAR BEV,
  camera / LiDAR / joint experts mixed by a per-cell router, CenterPoint head with velocity.
* ``save_host`` / ``load_host`` — safetensors + JSON checkpoints.
"""
from bfr.models.base import FusionHost, HostConfig
from bfr.models.bevfusion import BEVFusionHost
from bfr.models.checkpoint import HOSTS, build_host, load_host, save_host
from bfr.models.mome import MoMEHost
from bfr.models.pointfusion import PointFusionHost

__all__ = ["BEVFusionHost", "FusionHost", "HOSTS", "HostConfig", "MoMEHost", "PointFusionHost",
           "build_host", "load_host", "save_host"]

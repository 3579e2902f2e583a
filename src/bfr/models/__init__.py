"""Reference camera-LiDAR fusion hosts in pure PyTorch (trained by ``bfr train-host``, ``bfr.training.host``).

* ``PointFusionHost`` — MVX-Net analogue: FPN levels sampled at calibrated point projections,
  fused per point, pillars (sparse) -> BEV backbone -> CenterPoint head.
* ``BEVFusionHost`` — BEVFusion / MoME analogue: camera levels lifted to BEV, LiDAR BEV, dense fusion.
* ``save_host`` / ``load_host`` — safetensors + JSON checkpoints.
"""
from bfr.models.base import FusionHost, HostConfig
from bfr.models.bevfusion import BEVFusionHost
from bfr.models.checkpoint import HOSTS, build_host, load_host, save_host
from bfr.models.pointfusion import PointFusionHost

__all__ = ["BEVFusionHost", "FusionHost", "HOSTS", "HostConfig", "PointFusionHost",
           "build_host", "load_host", "save_host"]

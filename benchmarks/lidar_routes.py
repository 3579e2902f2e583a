"""Added latency of each BFR-L route, against a baseline measured in the same run.

    .venv/bin/python benchmarks/lidar_routes.py                 # small scale, a few seconds
    .venv/bin/python benchmarks/lidar_routes.py --scale paper   # MoME / Focals Conv-F boundary sizes

Two tables:
1. Each route alone at one boundary (eval mode, ``torch.no_grad``, median of ``--reps``). Dense
   rows: a BEV map (1, C, H, W) plus one LiDAR sweep; the baseline is one host-style 3x3
   conv-BN-ReLU C -> C layer on that map (a SECOND / BEV-backbone layer). Sparse rows: N active
   voxels of a 3D grid; the baseline is one host SubM 3x3x3 conv C -> C on them, in the same pure
   torch (spconv would be faster; the ratio compares like with like).
   ``paper`` uses the MoME BEV boundary (256 x 180 x 180 after ``shared_conv``, a ~34k-point
   nuScenes sweep, 32 x 1024 range image) and Focals Conv-F's x_conv3 (64 ch, spatial 11 x 400 x 352).
2. The toy fusion host end to end, bare and with BFR-L attached (ratio = added latency); the dense
   repair there is sized to the toy (16-wide candidates, 16 x 256 range image).
"""
from __future__ import annotations

import argparse
import copy
import json
import os
import statistics
import time
from pathlib import Path
from typing import Callable

import torch
from torch import nn

import bfr
from bfr.config import LidarRepairConfig
from bfr.host.toy import ToyFusionHost, toy_batch
from bfr.repair.candidates import neighbour_pairs, sparse_neighbours
from bfr.repair.lidar import build_lidar_repair
from bfr.sparse import SparseTensor

SCALES = {
    # dense: channels, (H, W), BEV range, points, range image; sparse: channels, sites, spatial shape
    "small": dict(dense_c=64, bev=(64, 64), bev_range=[-51.2, -51.2, 51.2, 51.2], points=8000,
                  range_image={"beams": 32, "azimuth_bins": 256, "fov_deg": [-30.0, 10.0]},
                  sparse_c=64, sites=5000, shape=(11, 100, 88)),
    "paper": dict(dense_c=256, bev=(180, 180), bev_range=[-54.0, -54.0, 54.0, 54.0], points=34000,
                  range_image={"beams": 32, "azimuth_bins": 1024, "fov_deg": [-30.0, 10.0]},
                  sparse_c=64, sites=20000, shape=(11, 400, 352)),
}
DENSE_ROUTES = [[], ["adapter"], ["point"], ["range"], ["adapter", "point", "range"]]
SPARSE_ROUTES = [[], ["neighbour"], ["mlp"], ["neighbour", "mlp"]]


def interleaved_ms(calls: dict[str, Callable[[], object]], reps: int) -> dict[str, float]:
    """Median wall time (ms) of each call; every repetition runs all calls once, in turn, so slow
    phases of a shared machine hit the baseline and the routes alike."""
    times: dict[str, list[float]] = {k: [] for k in calls}
    with torch.no_grad():
        for fn in calls.values():
            fn()  # warm-up
        for _ in range(reps):
            for k, fn in calls.items():
                t0 = time.perf_counter()
                fn()
                times[k].append(1e3 * (time.perf_counter() - t0))
    return {k: statistics.median(v) for k, v in times.items()}


def params(m: nn.Module) -> int:
    return sum(p.numel() for p in m.parameters())


def sweep(n: int, bev_range: list[float], g: torch.Generator) -> torch.Tensor:
    """n points (x, y, z, intensity, time) spread over the BEV range, z in [-2, 1]."""
    x0, y0, x1, y1 = bev_range
    u = torch.rand(n, 5, generator=g)
    return torch.stack([x0 + (x1 - x0) * u[:, 0], y0 + (y1 - y0) * u[:, 1], -2 + 3 * u[:, 2], u[:, 3],
                        0.05 * u[:, 4]], dim=1)


def sparse_sites(n: int, shape: tuple[int, ...], channels: int, g: torch.Generator) -> SparseTensor:
    """~n distinct voxels clustered in blobs (LiDAR returns are surface-like, not uniform)."""
    centres = torch.stack([torch.randint(0, s, (max(1, n // 50),), generator=g) for s in shape], 1)
    pick = centres[torch.randint(0, len(centres), (2 * n,), generator=g)]
    jitter = torch.randint(-4, 5, (2 * n, len(shape)), generator=g)
    coords = torch.minimum((pick + jitter).clamp_min(0), torch.tensor(shape) - 1)
    idx = torch.unique(torch.cat([torch.zeros(2 * n, 1, dtype=torch.long), coords], 1), dim=0)[:n]
    return SparseTensor(torch.relu(torch.randn(len(idx), channels, generator=g)), idx.int(), shape, 1)


class SubMConvReference(nn.Module):
    """A host sparse stage layer in pure torch: SubM 3x3x3 conv C -> C (bias-free, like spconv's host
    convs) on the sites' own support, + ReLU. It stands in for one spconv SubMConv3d of conv3 / conv4."""

    def __init__(self, channels: int) -> None:
        super().__init__()
        self.weight = nn.Parameter(torch.randn(27, channels, channels) / (27 * channels) ** 0.5)

    def forward(self, st: SparseTensor) -> torch.Tensor:
        out = torch.zeros_like(st.features)
        for k, (site, other) in enumerate(neighbour_pairs(sparse_neighbours(st.indices, st.spatial_shape))):
            out.index_add_(0, site, st.features.index_select(0, other) @ self.weight[k])
        return torch.relu(out)


def rows_for(boundary: str, modules: dict[str, nn.Module], calls: dict[str, Callable[[], object]],
             reps: int) -> list[dict]:
    """Time ``calls`` interleaved; the first entry is the baseline the ratios refer to."""
    ms = interleaved_ms(calls, reps)
    base = next(iter(ms.values()))
    return [dict(boundary=boundary, route=k, params=params(modules[k]), ms=ms[k], ratio=ms[k] / base) for k in calls]


def boundary_table(scale: dict, reps: int) -> list[dict]:
    g = torch.Generator().manual_seed(0)
    torch.manual_seed(0)
    c, (h, w) = scale["dense_c"], scale["bev"]
    bev = torch.relu(torch.randn(1, c, h, w, generator=g))
    pts = [sweep(scale["points"], scale["bev_range"], g)]
    x0, y0, x1, y1 = scale["bev_range"]
    grid = {"range": scale["bev_range"], "cell": [(x1 - x0) / w, (y1 - y0) / h]}
    base = "baseline: host 3x3 conv layer"
    dense = {base: nn.Sequential(nn.Conv2d(c, c, 3, 1, 1, bias=False), nn.BatchNorm2d(c), nn.ReLU()).eval()}
    for cands in DENSE_ROUTES:
        cfg = LidarRepairConfig("bev", c, candidates=cands, grid=grid, range_image=scale["range_image"])
        dense["+".join(cands) or "router only"] = build_lidar_repair(cfg).eval()
    calls = {k: (lambda m=m: m(bev)) if k == base else (lambda m=m: m(bev, pts)) for k, m in dense.items()}
    rows = rows_for(f"dense {c}x{h}x{w}", dense, calls, reps)
    c = scale["sparse_c"]
    st = sparse_sites(scale["sites"], scale["shape"], c, g)
    base = "baseline: host SubM 3^3 conv"
    sparse = {base: SubMConvReference(c)}
    for cands in SPARSE_ROUTES:
        cfg = LidarRepairConfig("x_conv3", c, kind="sparse", candidates=cands)
        sparse["+".join(cands) or "router only"] = build_lidar_repair(cfg).eval()
    calls = {k: (lambda m=m: m(st)) for k, m in sparse.items()}
    return rows + rows_for(f"sparse {c}ch N={len(st.features)}", sparse, calls, reps)


def toy_host_table(reps: int) -> list[dict]:
    torch.manual_seed(0)
    batch_host = ToyFusionHost(width=8, fpn_channels=[16, 16, 8]).eval()
    batch = toy_batch(batch_host, points_per_sample=2000)
    dense = LidarRepairConfig("pts_bbox_head.transformer:input[0]", 32, points=":input[0]['points']",
                              grid={"range": list(batch_host.bev_range), "cell": [1.25, 1.25]}, candidate_hidden=16,
                              range_image={"beams": 16, "azimuth_bins": 256, "fov_deg": [-25.0, 5.0]})
    sparse = LidarRepairConfig("backbone_3d.conv3[0]", 32, kind="sparse", candidates=["neighbour", "mlp"],
                               sparse_dims=2)
    # One host copy per variant, so the interleaved calls do not share hooks.
    variants = {"bare host": None, "+BFR-L dense (all routes)": [dense], "+BFR-L sparse": [sparse],
                "+BFR-L sparse + dense": [sparse, dense]}
    models: dict[str, nn.Module] = {}
    for name, lidar in variants.items():
        host = copy.deepcopy(batch_host)
        models[name] = host if lidar is None else bfr.attach(host, bfr.RepairConfig(lidar=lidar)).eval()
    counted = {k: (m if k == "bare host" else m.repairs) for k, m in models.items()}
    calls = {k: (lambda m=m: m(batch)) for k, m in models.items()}
    return rows_for("toy host (2 samples)", counted, calls, reps)


def print_table(rows: list[dict]) -> None:
    print(f"{'boundary':<26} {'route':<32} {'params':>10} {'ms':>10} {'x baseline':>10}")
    for r in rows:
        print(f"{r['boundary']:<26} {r['route']:<32} {r['params']:>10,d} {r['ms']:>10.2f} {r['ratio']:>10.2f}")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--scale", choices=sorted(SCALES), default="small",
                    help="boundary sizes: 'small' (seconds) or 'paper' (MoME BEV and Focals x_conv3 sizes)")
    ap.add_argument("--reps", type=int, default=10, help="timed repetitions per row (median reported)")
    ap.add_argument("--threads", type=int, default=1,
                    help="torch intra-op threads (default 1: stable on a shared machine; 0 keeps torch's default)")
    ap.add_argument("--json", type=Path, default=None, help="also write the rows to this JSON file (atomically)")
    args = ap.parse_args()
    if args.threads:
        torch.set_num_threads(args.threads)
    print(f"torch {torch.__version__}, {torch.get_num_threads()} threads, CPU, scale={args.scale}, reps={args.reps}")
    rows = boundary_table(SCALES[args.scale], args.reps)
    print_table(rows)
    print()
    toy = toy_host_table(args.reps)
    print_table(toy)
    if args.json:
        tmp = args.json.with_name(args.json.name + ".tmp")
        tmp.write_text(json.dumps({"scale": args.scale, "threads": torch.get_num_threads(), "rows": rows + toy},
                                  indent=2))
        os.replace(tmp, args.json)


if __name__ == "__main__":
    main()

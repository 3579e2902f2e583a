"""Overhead of an attached repair: inference latency and repair-training cost.

Measures, in one run and on the same machine:
  * forward latency (median over repeats, calls interleaved) of the frozen host vs the repaired host;
  * one training step (forward + backward + AdamW): repair training (only the repair in the optimizer,
    host frozen) vs full fine-tuning of the same host, in time and in memory. Memory is reported two ways:
    the exact bytes a step must hold (tensors saved for backward, counted with
    ``torch.autograd.graph.saved_tensors_hooks``, plus gradients and the two AdamW moments), and the rise of
    the peak resident set size above the set-up size, measured in a fresh subprocess per mode.

Hosts: ``toy`` (``bfr.host.toy.ToyFusionHost`` at realistic proportions, BFR-C on its FPN) or a reference
host (``pointfusion`` / ``bevfusion``, its recipe's variant, fed the real KITTI fixture frames).

    .venv/bin/python benchmarks/overhead.py                                  # toy host, BFR-C
    .venv/bin/python benchmarks/overhead.py --host pointfusion --variant cl  # reference host, BFR-CL
    .venv/bin/python benchmarks/overhead.py --quick                          # smaller, fewer repeats
"""
from __future__ import annotations

import argparse
import json
import subprocess
import sys
from pathlib import Path
from typing import Any

import torch

import bfr
from bfr.bench.profile import median_ms, peak_rss_mb, rss_mb

FIXTURES = Path(__file__).resolve().parents[1] / "tests" / "data" / "fixtures" / "kitti"


def build(args: argparse.Namespace) -> tuple[torch.nn.Module, Any, bfr.RepairConfig]:
    """(host, batch, repair config) for the chosen host."""
    torch.manual_seed(0)
    if args.host == "toy":
        from bfr.host.toy import ToyFusionHost, toy_batch

        fpn = [64] * 4 if not args.quick else [32] * 3
        host = ToyFusionHost(width=32 if not args.quick else 16, levels=len(fpn), depth=3 if not args.quick else 1,
                             fpn_channels=fpn, point_channels=64, bev=(128, 128) if not args.quick else (64, 64))
        batch = toy_batch(host, batch_size=2, image_hw=(192, 640) if not args.quick else (96, 320),
                          points_per_sample=20000 if not args.quick else 4000)
        config = bfr.RepairConfig(camera=bfr.CameraRepairConfig("img_neck", fpn, bottleneck=64))
        return host.eval(), batch, config
    from bfr.data.kitti import KittiDataset
    from bfr.host.recipes import recipe_for_host
    from bfr.models.base import HostConfig
    from bfr.models.checkpoint import build_host

    host = build_host(HostConfig(model=args.host)).eval()
    frames = [KittiDataset(FIXTURES, split="val")[i] for i in (0, 1)]
    return host, host.preprocess(frames), recipe_for_host(host, args.variant)


def step_loss(model: torch.nn.Module, batch: Any) -> torch.Tensor:
    out = model.loss(batch)
    return out[0] if isinstance(out, tuple) else out


def train_step(mode: str, args: argparse.Namespace):
    """A training-step closure for ``mode`` ("repair": only the repair in AdamW; "full": every host weight)."""
    host, batch, config = build(args)
    if mode == "repair":
        model = bfr.attach(host, config).train()
        params = model.trainable_parameters()
    else:
        model = host.train()
        params = list(host.parameters())
    opt = torch.optim.AdamW(params, lr=1e-4)

    def step() -> None:
        loss = step_loss(model, batch)
        opt.zero_grad(set_to_none=True)
        loss.backward()
        opt.step()

    return step, model, batch, params


def training_state_mb(mode: str, args: argparse.Namespace) -> float:
    """Bytes a training step must hold: tensors saved for backward + gradients + AdamW moments (MiB)."""
    _, model, batch, params = train_step(mode, args)
    seen: dict[int, int] = {}

    def pack(t: torch.Tensor) -> torch.Tensor:
        seen[t.untyped_storage().data_ptr()] = t.untyped_storage().nbytes()
        return t

    with torch.autograd.graph.saved_tensors_hooks(pack, lambda t: t):
        loss = step_loss(model, batch)
    loss.backward()
    param_bytes = sum(p.numel() * p.element_size() for p in params)
    return (sum(seen.values()) + 3 * param_bytes) / 2**20  # saved + grad + two AdamW moments


def peak_memory_child(mode: str, args: argparse.Namespace, steps: int = 3) -> dict:
    """Run in a subprocess: the peak-RSS rise of ``steps`` training steps above the set-up RSS."""
    step, _, _, params = train_step(mode, args)
    base = rss_mb()
    for _ in range(steps):
        step()
    return {"peak_rise_mb": peak_rss_mb() - base, "trainable": sum(p.numel() for p in params)}


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--host", choices=["toy", "pointfusion", "bevfusion"], default="toy", help="host to measure")
    ap.add_argument("--variant", choices=["c", "l", "cl"], default="cl", help="repair of a reference host")
    ap.add_argument("--quick", action="store_true", help="smaller toy host and fewer repeats")
    ap.add_argument("--repeats", type=int, default=None, help="timed repeats per measurement (default 20, quick 5)")
    ap.add_argument("--threads", type=int, default=2, help="torch CPU threads (default 2)")
    ap.add_argument("--child", choices=["repair", "full"], help=argparse.SUPPRESS)
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    repeats = args.repeats or (5 if args.quick else 20)
    if args.child:
        print(json.dumps(peak_memory_child(args.child, args)))
        return 0

    host, batch, config = build(args)
    twin, _, _ = build(args)
    repaired = bfr.attach(twin, config).eval()
    with torch.no_grad():
        host_ms, rep_ms = median_ms([lambda: host(batch), lambda: repaired(batch)], repeats)
    n_host = sum(p.numel() for p in host.parameters())
    n_rep = sum(p.numel() for p in repaired.trainable_parameters())
    (full_step, *_), (repair_step, *_) = train_step("full", args), train_step("repair", args)
    full_ms, repair_ms = median_ms([full_step, repair_step], max(3, repeats // 2))
    state = {mode: training_state_mb(mode, args) for mode in ("full", "repair")}
    child = {}
    for mode in ("full", "repair"):
        cmd = [sys.executable, __file__, "--child", mode, "--host", args.host, "--variant", args.variant,
               "--threads", str(args.threads)] + (["--quick"] if args.quick else [])
        child[mode] = json.loads(subprocess.run(cmd, check=True, capture_output=True, text=True).stdout)

    print(f"host {args.host}: {n_host / 1e6:.3f} M params; repair BFR-{config.variant.upper()}: "
          f"{n_rep / 1e6:.3f} M params; torch threads {args.threads}; repeats {repeats}")
    print(f"| {'measure':<40} | {'baseline':>12} | {'with BFR':>12} | {'ratio':>6} |")
    print(f"|{'-' * 42}|{'-' * 14}|{'-' * 14}|{'-' * 8}|")
    rows = [
        ("forward latency, ms (host vs repaired)", host_ms, rep_ms),
        ("train step, ms (full FT vs repair)", full_ms, repair_ms),
        ("saved activations + grads + AdamW, MB", state["full"], state["repair"]),
        ("train step peak RSS rise, MB", child["full"]["peak_rise_mb"], child["repair"]["peak_rise_mb"]),
        ("trainable parameters, M", child["full"]["trainable"] / 1e6, child["repair"]["trainable"] / 1e6),
    ]
    for name, base, new in rows:
        print(f"| {name:<40} | {base:>12.2f} | {new:>12.2f} | {new / base:>6.3f} |")
    return 0


if __name__ == "__main__":
    sys.exit(main())

"""Overhead of an attached repair on a host of realistic proportions (issue 2, item 5).

Measures, in one run and on the same machine:
  * forward latency (median over repeats) of the frozen host vs the repaired host (BFR-C at every FPN level);
  * one training step (forward + backward + AdamW) and its peak memory: repair training (only the repair
    in the optimizer, host frozen) vs full fine-tuning of the same host.
Peak memory is measured in a fresh subprocess per mode as the rise of the peak resident set size above
the resident size after set-up (``getrusage`` on Linux), so modes cannot pollute each other.

    .venv/bin/python benchmarks/overhead.py            # full
    .venv/bin/python benchmarks/overhead.py --quick    # smaller host, fewer repeats
"""
from __future__ import annotations

import argparse
import json
import subprocess
import sys

import torch

import bfr
from bfr.bench.profile import median_ms, peak_rss_mb, rss_mb
from bfr.host.toy import ToyFusionHost, toy_batch


def build(quick: bool) -> tuple[ToyFusionHost, dict, list[int]]:
    torch.manual_seed(0)
    fpn = [64] * 4 if not quick else [32] * 3
    host = ToyFusionHost(width=32 if not quick else 16, levels=len(fpn), depth=3 if not quick else 1,
                         fpn_channels=fpn,
                         point_channels=64, bev=(128, 128) if not quick else (64, 64))
    batch = toy_batch(host, batch_size=2, image_hw=(192, 640) if not quick else (96, 320),
                      points_per_sample=20000 if not quick else 4000)
    return host.eval(), batch, fpn


def repaired_of(host: ToyFusionHost, fpn: list[int]) -> bfr.RepairedHost:
    return bfr.attach(host, bfr.RepairConfig(camera=bfr.CameraRepairConfig("img_neck", fpn, bottleneck=64)))


def train_step(mode: str, quick: bool):
    """A training-step closure for ``mode`` ("repair": only BFR-C in AdamW; "full": every host weight)."""
    host, batch, fpn = build(quick)
    if mode == "repair":
        model = repaired_of(host, fpn).train()
        params = model.trainable_parameters()
    else:
        model = host.train()
        params = list(host.parameters())
    opt = torch.optim.AdamW(params, lr=1e-4)

    def step() -> None:
        loss = model.loss(batch)
        opt.zero_grad(set_to_none=True)
        loss.backward()
        opt.step()

    return step, sum(p.numel() for p in params)


def training_state_mb(mode: str, quick: bool) -> float:
    """Bytes a training step must hold: tensors saved for backward + gradients + AdamW moments.

    Counted exactly with ``torch.autograd.graph.saved_tensors_hooks`` (storages de-duplicated), so it
    does not depend on the allocator or on machine load.
    """
    host, batch, fpn = build(quick)
    model = repaired_of(host, fpn).train() if mode == "repair" else host.train()
    params = model.trainable_parameters() if mode == "repair" else list(host.parameters())
    seen: dict[int, int] = {}

    def pack(t: torch.Tensor) -> torch.Tensor:
        seen[t.untyped_storage().data_ptr()] = t.untyped_storage().nbytes()
        return t

    with torch.autograd.graph.saved_tensors_hooks(pack, lambda t: t):
        loss = model.loss(batch)
    loss.backward()
    param_bytes = sum(p.numel() * p.element_size() for p in params)
    return (sum(seen.values()) + 3 * param_bytes) / 2**20  # saved + grad + two AdamW moments


def peak_memory_child(mode: str, quick: bool, steps: int) -> dict:
    """Run in a subprocess: the peak-RSS rise of ``steps`` training steps above the set-up RSS."""
    step, n = train_step(mode, quick)
    base = rss_mb()
    for _ in range(steps):
        step()
    return {"peak_rise_mb": peak_rss_mb() - base, "trainable": n}


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--quick", action="store_true", help="smaller host and fewer repeats (for CI smoke runs)")
    ap.add_argument("--repeats", type=int, default=None, help="timed repeats per measurement (default 20, quick 5)")
    ap.add_argument("--threads", type=int, default=2, help="torch CPU threads (default 2)")
    ap.add_argument("--child", choices=["repair", "full"], help=argparse.SUPPRESS)
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    repeats = args.repeats or (5 if args.quick else 20)
    if args.child:
        print(json.dumps(peak_memory_child(args.child, args.quick, 3)))
        return 0

    host, batch, fpn = build(args.quick)
    twin, _, _ = build(args.quick)
    repaired = repaired_of(twin, fpn).eval()
    with torch.no_grad():
        host_ms, rep_ms = median_ms([lambda: host(batch), lambda: repaired(batch)], repeats)
    n_host = sum(p.numel() for p in host.parameters())
    n_rep = sum(p.numel() for p in repaired.trainable_parameters())
    (full_step, _), (repair_step, _) = train_step("full", args.quick), train_step("repair", args.quick)
    full_ms, repair_ms = median_ms([full_step, repair_step], max(3, repeats // 2))

    child = {}
    for mode in ("full", "repair"):
        cmd = [sys.executable, __file__, "--child", mode, "--repeats", str(repeats), "--threads", str(args.threads)]
        cmd += ["--quick"] if args.quick else []
        child[mode] = json.loads(subprocess.run(cmd, check=True, capture_output=True, text=True).stdout)

    print(f"host: {n_host / 1e6:.3f} M params; BFR-C on {len(fpn)} FPN levels: {n_rep / 1e6:.3f} M params; "
          f"torch threads {args.threads}; repeats {repeats}")
    print(f"| {'measure':<40} | {'baseline':>12} | {'with BFR':>12} | {'ratio':>6} |")
    print(f"|{'-' * 42}|{'-' * 14}|{'-' * 14}|{'-' * 8}|")
    rows = [
        ("forward latency, ms (host vs repaired)", host_ms, rep_ms),
        ("train step, ms (full FT vs repair)", full_ms, repair_ms),
        ("train step peak RSS rise, MB", child["full"]["peak_rise_mb"], child["repair"]["peak_rise_mb"]),
        ("saved activations + grads + AdamW, MB", training_state_mb("full", args.quick),
         training_state_mb("repair", args.quick)),
        ("trainable parameters, M", child["full"]["trainable"] / 1e6, child["repair"]["trainable"] / 1e6),
    ]
    for name, base, new in rows:
        print(f"| {name:<40} | {base:>12.2f} | {new:>12.2f} | {new / base:>6.3f} |")
    return 0


if __name__ == "__main__":
    sys.exit(main())

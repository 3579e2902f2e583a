"""``bfr demo``: the smallest end-to-end run of what exists (it grows with every issue).

Today it builds the embedded toy fusion host, attaches BFR-C at its FPN, prints the
trainable-parameter line and the bitwise identity certificate, trains the repair for a few steps
through the frozen host's loss, proves that no host byte changed, and saves / reloads the repair.
"""
from __future__ import annotations

import argparse
from pathlib import Path

import torch

import bfr
from bfr.host.toy import ToyFusionHost, toy_batch


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("demo", help="run the embedded end-to-end demo",
                       description="Attach BFR-C to the embedded toy host, certify the exact identity, "
                       "train the repair a few steps and show that the host is untouched.")
    p.add_argument("--out", default="runs/demo", help="output folder for the saved repair (default: runs/demo)")
    p.add_argument("--steps", type=int, default=20, help="repair training steps (default: 20)")
    p.add_argument("--seed", type=int, default=0, help="random seed (default: 0)")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    torch.manual_seed(args.seed)
    host = ToyFusionHost(width=8, fpn_channels=[16, 16, 16]).eval()
    batch = toy_batch(host, seed=args.seed)
    before = {k: v.clone() for k, v in host.state_dict().items()}
    config = bfr.RepairConfig(camera=bfr.CameraRepairConfig("img_neck", [16, 16, 16], bottleneck=16, groups=4))
    print(f"host: {type(host).__name__}; repair: BFR-C at {config.camera.boundary!r}")
    repaired = bfr.attach(host, config)
    repaired.print_trainable_parameters()
    print(repaired.verify_identity(batch))

    repaired.train()
    opt = torch.optim.AdamW(repaired.trainable_parameters(), lr=config.camera.lr)
    for step in range(args.steps):
        loss = repaired.loss(toy_batch(host, seed=1000 + step))
        opt.zero_grad()
        loss.backward()
        opt.step()
    print(f"trained the repair for {args.steps} steps (last loss {loss.item():.4f})")
    unchanged = all(torch.equal(before[k], v) for k, v in host.state_dict().items())
    print(f"host parameters and BatchNorm statistics byte-identical after training: {unchanged}")
    out = repaired.save_repair(Path(args.out) / "repair")
    repaired.eval()
    with torch.no_grad():
        ref = repaired(batch)
    reloaded = bfr.load_repair(repaired.detach(), out)
    with torch.no_grad():
        again = reloaded(batch)
    same = all(torch.equal(ref[k], again[k]) for k in ref)
    size = (out / "repair.safetensors").stat().st_size
    print(f"saved the repair to {out} ({size / 1024:.1f} KiB); reloaded outputs bitwise equal: {same}")
    return 0 if unchanged and same else 1

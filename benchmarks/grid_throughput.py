"""Grid scoring throughput: every model of a frozen host one at a time (the baseline) against one pass
through the host's prefix for all of them (``bfr.host.prefix.SharedPrefix``), on the same frames and models,
interleaved, in one run.

    .venv/bin/python benchmarks/grid_throughput.py [--frames 8] [--batch-size 4] [--repeats 3] [--threads 1]

Models: the shipped PointFusionHost and its three shipped repairs (BFR-C, BFR-L, BFR-CL); then the same with a
fine-tuned copy (every host weight moved, as full fine-tuning leaves it: it shares nothing) and Tent added.
Frames: val frames of world seed 7, generated in the run. Throughput is model-frames per CPU-second of this
process (``time.process_time``), which other jobs on the machine do not inflate; both paths check that they
return the same detections.
"""
from __future__ import annotations

import argparse
import statistics
import time
from pathlib import Path

import numpy as np
import torch

import bfr
from bfr.baselines.tent import Tent
from bfr.host.prefix import SharedPrefix
from bfr.models import load_host
from bfr.sim.generate import generate_frame, stream_frames

ASSETS = Path(bfr.__file__).resolve().parent / "assets"
REPAIRS = ("pointfusion-c", "pointfusion-l", "pointfusion-cl")


def models(extra: bool) -> dict:
    """Host + the three shipped repairs (each on its own host copy, as ``bfr grid`` loads them); with
    ``extra`` a fine-tuned stand-in and Tent."""
    host_dir = ASSETS / "hosts" / "pointfusion"
    out = {"host": load_host(host_dir).eval()}
    out.update({r: bfr.load_repair(load_host(host_dir), ASSETS / "repairs" / r).eval() for r in REPAIRS})
    if extra:
        tuned = load_host(host_dir).eval()
        torch.manual_seed(0)
        with torch.no_grad():
            for p in tuned.parameters():
                p.add_(1e-3 * torch.randn_like(p))
        out["fine-tuned"] = tuned
        out["tent"] = Tent(load_host(host_dir))
    return out


def one_at_a_time(ms: dict, batches: list) -> dict:
    return {n: [d for frames in batches for d in m.predict(m.preprocess(frames))] for n, m in ms.items()}


def shared(ms: dict, batches: list) -> dict:
    prefix = SharedPrefix(ms)
    out: dict = {n: [] for n in ms}
    for frames in batches:
        for n, dets in prefix.call("predict", lambda m: m.preprocess(frames)).items():
            out[n] += dets
    return out


def same(a: dict, b: dict) -> bool:
    return all(len(a[n]) == len(b[n]) and all(np.array_equal(x["score"], y["score"]) for x, y in zip(a[n], b[n]))
               for n in a)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--frames", type=int, default=8, help="val frames of world seed 7 (default 8)")
    ap.add_argument("--batch-size", type=int, default=4, help="frames per forward (default 4, as bfr grid)")
    ap.add_argument("--repeats", type=int, default=3, help="timed repeats of each path (median; default 3)")
    ap.add_argument("--threads", type=int, default=1, help="torch threads (default 1, as bfr grid's workers)")
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    frames = [generate_frame(7, k).frame for k in stream_frames("val", args.frames)]
    batches = [frames[i:i + args.batch_size] for i in range(0, len(frames), args.batch_size)]
    print(f"{len(frames)} frames of world seed 7, batches of {args.batch_size}, {args.threads} thread(s), "
          f"median of {args.repeats}\n")
    print("| models | path | model-frames / CPU-s | ratio |")
    print("|---|---|---|---|")
    for extra in (False, True):
        ms = models(extra)
        label = "host + BFR-C + BFR-L + BFR-CL" + (" + FT + Tent" if extra else "")
        times: dict[str, list[float]] = {"one at a time": [], "shared prefix": []}
        results = {}
        for _ in range(args.repeats):
            for path, fn in (("one at a time", one_at_a_time), ("shared prefix", shared)):
                if extra:
                    ms["tent"].reset()
                t0 = time.process_time()
                results[path] = fn(ms, batches)
                times[path].append(time.process_time() - t0)
        assert same(results["one at a time"], results["shared prefix"]), "the two paths disagree"
        rate = {p: len(ms) * len(frames) / statistics.median(t) for p, t in times.items()}
        for p in rate:
            print(f"| {label} | {p} | {rate[p]:.2f} | {rate[p] / rate['one at a time']:.2f} |")


if __name__ == "__main__":
    main()

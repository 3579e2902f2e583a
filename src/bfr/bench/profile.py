"""Efficiency of a host and its repairs (``bfr profile``), the paper's Table 5.

Per model: parameters (M) and the plug-in's share, latency (median ms over repeats of
``predict(preprocess(frames))``: pre- and post-processing included), FPS, peak memory, and GFLOPs
counted with ``torch.utils.flop_counter.FlopCounterMode`` (plug-in GFLOPs = repaired - host).
Timing calls are interleaved across models so machine load hits them alike. Peak memory is
``torch.cuda.max_memory_allocated`` on CUDA; on the CPU it is the rise of the peak resident set
size above the resident size after set-up, measured in a fresh subprocess per model.
"""
from __future__ import annotations

import argparse
import dataclasses
import json
import resource
import statistics
import subprocess
import sys
import time
from pathlib import Path
from typing import Any, Callable, Sequence

import torch
from torch.utils.flop_counter import FlopCounterMode
from tqdm import tqdm

from bfr.cli_fields import add_config_arguments, check_fields, config_field, config_from_args


@dataclasses.dataclass
class ProfileConfig:
    """What ``bfr profile`` measures; each field's ``help`` is its flag's help."""

    host: str = config_field(help="host checkpoint folder, or a shipped host's name (`bfr models`)")
    data: str = config_field(help="dataset root whose frames are fed: KITTI layout or a nuScenes release")
    repair: tuple[str, ...] = config_field((), help="repair folder or training run, or a shipped repair's name "
                                           "(`bfr models`), [NAME=]DIR (repeatable)", repeat=True)
    split: str = config_field("val", help="ImageSets split")
    batch_size: int = config_field(1, help="frames per call (--batch is the old spelling)", aliases=("--batch",), min=1)
    repeats: int = config_field(20, help="timed repeats", min=1)
    threads: int = config_field(2, help="torch CPU threads", min=1)
    json: str | None = config_field(None, help="also write the rows to this JSON file (none: print only)")

    def __post_init__(self) -> None:
        check_fields(self)


def median_ms(fns: Sequence[Callable[[], Any]], repeats: int, bar: Any = None) -> list[float]:
    """Median wall time (ms) of each function over ``repeats``, calls interleaved, after a warm-up;
    ``bar`` (a tqdm bar) advances once per repeat."""
    for fn in fns:
        fn()
    times: list[list[float]] = [[] for _ in fns]
    for _ in range(repeats):
        if bar is not None:
            bar.update()
        for fn, t in zip(fns, times):
            if torch.cuda.is_available():
                torch.cuda.synchronize()
            t0 = time.perf_counter()
            fn()
            if torch.cuda.is_available():
                torch.cuda.synchronize()
            t.append((time.perf_counter() - t0) * 1e3)
    return [statistics.median(t) for t in times]


def rss_mb() -> float:
    """Current resident set size of this process in MiB (Linux)."""
    with open("/proc/self/statm") as f:
        return int(f.read().split()[1]) * resource.getpagesize() / 2**20


def peak_rss_mb() -> float:
    """Peak resident set size of this process so far in MiB (Linux ``ru_maxrss`` is in KiB)."""
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024


def gflops(fn: Callable[[], Any]) -> float:
    """GFLOPs of one call, counted by ``FlopCounterMode`` (matmuls and convolutions)."""
    counter = FlopCounterMode(display=False)
    with counter:
        fn()
    return counter.get_total_flops() / 1e9


def _load(host: str, repair: str | None) -> Any:
    import bfr
    from bfr.models.checkpoint import load_host
    from bfr.runs import resolve_repair_dir

    model = load_host(host).eval()
    if repair:
        model = bfr.load_repair(model, resolve_repair_dir(repair)).eval()
    return model.to("cuda") if torch.cuda.is_available() else model


def _frames(data: str, split: str, n: int) -> list[Any]:
    from bfr.data.layout import open_split

    ds = open_split(data, split)
    if len(ds) < n:
        raise ValueError(f"{data}: split {split!r} has {len(ds)} frames, fewer than --batch-size {n}")
    return [ds[i] for i in range(n)]


def _peak_child(host: str, repair: str | None, data: str, split: str, batch: int) -> float:
    model, frames = _load(host, repair), _frames(data, split, batch)
    with torch.no_grad():
        base = rss_mb()
        for _ in range(3):
            model.predict(model.preprocess(frames))
    return peak_rss_mb() - base


def profile(host: str, repairs: Sequence[str], data: str, split: str = "val", batch: int = 1,
            repeats: int = 20, progress: bool = False) -> list[dict[str, Any]]:
    """One row per model (the host first): params, plug-in params, latency, FPS, memory, GFLOPs.

    ``progress``: one bar over loading, the timed repeats, FLOP counting and the memory runs."""
    # bfr.bench.grid loads the corruption suite, which the timers this module lends the benchmarks
    # (median_ms, rss_mb) and its peak-memory child process do without
    from bfr.bench.grid import model_specs

    specs = model_specs(list(repairs))
    bar = tqdm(total=3 * len(specs) + repeats, desc="profile", unit="step", disable=not progress, leave=False)
    models = []
    for spec in specs:
        bar.set_postfix_str(f"loading {spec.name}")
        models.append(_load(host, spec.repair))
        bar.update()
    frames = _frames(data, split, batch)
    calls = [(lambda m=m: m.predict(m.preprocess(frames))) for m in models]
    with torch.no_grad():
        bar.set_postfix_str("timing")
        latency = median_ms(calls, repeats, bar)
        bar.set_postfix_str("counting FLOPs")
        flops = []
        for c in calls:
            flops.append(gflops(c))
            bar.update()
    bar.set_postfix_str("peak memory")
    rows = []
    for spec, model, ms, gf in zip(specs, models, latency, flops):
        bar.update()
        if torch.cuda.is_available():
            torch.cuda.reset_peak_memory_stats()
            with torch.no_grad():
                calls[specs.index(spec)]()
            peak = torch.cuda.max_memory_allocated() / 2**20
        else:
            cmd = [sys.executable, "-m", "bfr.bench.profile", "--child", host, spec.repair or "", data, split,
                   str(batch)]
            peak = float(subprocess.run(cmd, check=True, capture_output=True, text=True).stdout.split()[-1])
        plug = sum(p.numel() for p in model.trainable_parameters()) if hasattr(model, "repairs") else 0
        total = sum(p.numel() for p in model.parameters())
        rows.append({"model": spec.name, "params_m": total / 1e6, "plugin_params_m": plug / 1e6,
                     "latency_ms": ms, "fps": 1e3 * batch / ms, "peak_mb": peak, "gflops": gf,
                     "plugin_gflops": gf - flops[0], "device": "cuda" if torch.cuda.is_available() else "cpu"})
    bar.close()
    return rows


def format_rows(rows: list[dict[str, Any]]) -> str:
    head = "| model | params (M) | plug-in (M) | latency (ms) | FPS | peak mem (MB) | GFLOPs | plug-in GFLOPs |"
    lines = [head, "|---|---|---|---|---|---|---|---|"]
    for r in rows:
        lines.append(f"| {r['model']} | {r['params_m']:.3f} | {r['plugin_params_m']:.3f} | {r['latency_ms']:.1f} | "
                     f"{r['fps']:.2f} | {r['peak_mb']:.0f} | {r['gflops']:.2f} | {r['plugin_gflops']:+.3f} |")
    return "\n".join(lines)


def register(sub: Any) -> None:
    p = sub.add_parser("profile", help="parameters, latency, FPS, memory and GFLOPs of a host and its repairs",
                       description=__doc__.split("\n\n")[1], formatter_class=argparse.RawDescriptionHelpFormatter)
    add_config_arguments(p, ProfileConfig)
    p.set_defaults(func=run)


def run(args: Any) -> int:
    cfg = config_from_args(ProfileConfig, args)
    torch.set_num_threads(cfg.threads)
    rows = profile(cfg.host, cfg.repair, cfg.data, cfg.split, cfg.batch_size, cfg.repeats, progress=True)
    print(format_rows(rows))
    if cfg.json:
        from bfr.data._io import atomic_write_text

        atomic_write_text(Path(cfg.json), json.dumps(rows, indent=2))
    return 0


if __name__ == "__main__":  # the per-model peak-memory child of ``profile`` on the CPU
    if len(sys.argv) == 7 and sys.argv[1] == "--child":
        torch.set_num_threads(2)
        _, _, h, r, d, sp, b = sys.argv
        print(_peak_child(h, r or None, d, sp, int(b)))

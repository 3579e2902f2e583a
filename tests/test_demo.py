"""`bfr demo` end to end: a small version by default, the real one marked slow."""
from __future__ import annotations

import json
from pathlib import Path

import pytest

import bfr
from bfr import demo
from bfr.cli import main
from bfr.host.recipes import recipe_for_host
from bfr.models.checkpoint import load_host

from _world import tiny_host


@pytest.fixture()
def tiny_assets(tmp_path, monkeypatch):
    """Ship a tiny untrained host and identity repairs in place of the package assets."""
    host_dir = tiny_host(tmp_path / "assets" / demo.DEMO_HOST)
    host = load_host(host_dir)
    for name, rel in demo.DEMO_REPAIRS.items():  # "BFR-CL": "pointfusion-cl"
        variant = name.removeprefix("BFR-").lower()
        repaired = bfr.attach(load_host(host_dir), recipe_for_host(host, variant, bottleneck=8))
        repaired.save_repair(tmp_path / "assets" / rel)
    monkeypatch.setattr(demo, "asset", lambda rel: tmp_path / "assets" / rel)
    return tmp_path


def test_demo_runs_the_whole_pipeline_on_generated_frames(tiny_assets, capsys):
    out = tiny_assets / "out"
    assert main(["demo", "--out", str(out), "--frames", "1", "--bootstrap", "10", "--threads", "1"]) == 0
    printed = capsys.readouterr().out
    assert "identity certificate" in printed and "trainable params:" in printed
    assert "Average (AP_cor)" in printed and "report:" in printed
    report = json.loads((out / "grid" / "report" / "report.json").read_text())
    assert set(report["summary"]) == {"host", "BFR-C", "BFR-L", "BFR-CL"}
    # Untrained repairs are exact identities, so every delta is exactly zero.
    assert all(d["ap_cor"] == [0.0, 0.0, 0.0] for d in report["deltas"].values())
    assert (out / "data" / "ImageSets" / "val.txt").read_text().split() == ["200000"]  # the val stream
    assert len(report["summary"]["host"]["per_corruption"]) == 20


def test_grid_workers_give_the_numbers_of_one_process(tiny_assets):
    """Two worker processes (shards of the cells) write the same results as one process does."""
    out = {}
    for workers in (1, 2):
        out[workers] = tiny_assets / f"w{workers}"
        assert main(["demo", "--out", str(out[workers]), "--frames", "2", "--bootstrap", "5",
                     "--workers", str(workers)]) == 0
    one = sorted((out[1] / "grid" / "cells").glob("*/*.json"))
    assert len(one) == 21 * 5  # 21 cells x (host, 3 repairs, ground truth)
    for path in one:
        mine = json.loads(path.read_text())
        theirs = json.loads((out[2] / path.relative_to(out[1])).read_text())
        for key in ("frame_ids", "metrics", "detections"):
            assert mine.get(key) == theirs.get(key), (path, key)


DEMO_PAGE = Path(__file__).resolve().parents[1] / "docs" / "demo.md"
BEGIN, END = "<!-- bfr demo output -->", "<!-- end of bfr demo output -->"


def printed_results(text: str) -> str:
    """What ``bfr demo`` prints between its step-3 line and the report path (tables, deltas, notes)."""
    lines = text.splitlines()
    start = next(i for i, line in enumerate(lines) if line.startswith("[3/3]")) + 1
    stop = next(i for i, line in enumerate(lines) if line.startswith("report: "))
    return "\n".join(lines[start:stop]).strip()


def printed_block() -> str:
    text = DEMO_PAGE.read_text()
    return text[text.index(BEGIN) + len(BEGIN):text.index(END)].strip()


def test_the_demo_pages_block_has_the_printed_layout():
    """The block on docs/demo.md holds what ``print_report`` prints: Table 1, the three metrics, the deltas."""
    block = printed_block()
    assert block.startswith("| Group | Corruption | host | BFR-C | BFR-L | BFR-CL |")
    assert "| model | 3D@0.7 AP_clean | 3D@0.7 AP_cor |" in block
    assert "| model | quantity | delta 3D@0.7 [95% CI] | delta BEV@0.7 [95% CI] | delta 3D@0.5 [95% CI] |" in block
    assert "<u>" not in block


@pytest.mark.slow
def test_demo_with_shipped_checkpoints_prints_the_documented_table(tmp_path, capsys):
    """The real demo with its defaults prints exactly the tables on docs/demo.md (the numbers are reproducible)."""
    if demo.asset(demo.DEMO_HOST) is None:
        pytest.fail("no shipped host checkpoint: the demo would only run its first two steps")
    assert main(["demo", "--out", str(tmp_path)]) == 0
    assert printed_results(capsys.readouterr().out) == printed_block()


def test_demo_full_runs_the_five_severity_grid(tiny_assets, monkeypatch):
    """``--full`` asks the grid for severities 1-5 of every corruption, in its own run folder."""
    from bfr.bench import grid, report

    seen = {}

    def fake_grid(cfg, *a, **k):
        seen["cfg"] = cfg

    def fake_report(out, bootstrap):
        (Path(out) / "report").mkdir(parents=True, exist_ok=True)
        for name in ("table.md", "deltas.md"):
            (Path(out) / "report" / name).write_text("")
        return Path(out) / "report"

    monkeypatch.setattr(grid, "run_grid", fake_grid)
    monkeypatch.setattr(report, "write_report", fake_report)
    out = tiny_assets / "full"
    assert main(["demo", "--out", str(out), "--frames", "1", "--full", "--threads", "1", "--workers", "1"]) == 0
    cfg = seen["cfg"]
    assert cfg.severities == (1, 2, 3, 4, 5) and Path(cfg.out) == out / "grid-full"
    assert len(cfg.cells()) == 1 + 20 * 5

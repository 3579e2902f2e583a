"""The dev selection rule (``bfr report --select``): the highest robust score, ties within the paired interval
broken by the clean score, never on val."""
from __future__ import annotations

import json

import pytest

from bfr.bench import select as selection
from bfr.bench.layout import cell_dir
from bfr.bench.load import Run
from bfr.bench.select import choose, render_selection, select

from test_bench_report import hand_made_run


def test_a_tie_within_the_interval_goes_to_the_higher_clean_score():
    robust = {"e1": 50.0, "e2": 49.5, "e3": 45.0}
    clean = {"e1": 60.0, "e2": 62.0, "e3": 70.0}
    intervals = {"e2": (-0.5, -1.2, 0.3), "e3": (-5.0, -6.0, -4.0)}
    asked = []

    def paired(best, m):
        asked.append((best, m))
        return intervals[m]

    chosen, rows = choose(robust, clean, paired)
    assert chosen == "e2"  # e3 has the best clean AP but is clearly worse on AP_cor
    assert sorted(asked) == [("e1", "e2"), ("e1", "e3")]
    assert [(r["name"], r["tie"], r["chosen"]) for r in rows] == [("e1", True, False), ("e2", True, True),
                                                                    ("e3", False, False)]
    assert rows[0]["delta"] == rows[0]["lo"] == rows[0]["hi"] == 0.0


def test_a_clear_winner_is_chosen_whatever_its_clean_score():
    chosen, _ = choose({"a": 52.0, "b": 50.0}, {"a": 40.0, "b": 65.0}, lambda best, m: (-2.0, -3.1, -0.9))
    assert chosen == "a"


def test_selection_on_a_kitti_dev_grid_compares_every_corrupted_cell(tmp_path, monkeypatch):
    """hand_made_run: AP = 50 + 3 * model index - 5 * severity, so BFR-L has the highest AP_cor (and clean AP)."""
    run = hand_made_run(tmp_path / "run", models=("host", "BFR-C", "BFR-L"))
    run.config["split"] = "dev"
    calls = []

    def fake_bootstrap(r, a, b, cells, n, seed, metric):
        calls.append((a, b, sorted(cells)))
        return (-3.0, -4.0, -2.0)

    monkeypatch.setattr(selection, "grid_bootstrap", fake_bootstrap)
    result = select(run, n=10)
    assert result["chosen"] == "BFR-L" and result["robust"] == "AP_cor" and result["split"] == "dev"
    assert calls == [("BFR-L", "BFR-C", [("fog", 1), ("fog", 2), ("snow", 1), ("snow", 2)])]
    by_name = {r["name"]: r for r in result["rows"]}
    assert by_name["BFR-L"]["robust"] == pytest.approx(56.0 - 7.5) and by_name["BFR-C"]["clean"] == 53.0
    md = render_selection(result)
    assert "**BFR-L**" in md and "| BFR-C | 45.50 | 53.00 | -3.00 [-4.00, -2.00] | no |" in md
    json.dumps(result)  # selection.json holds it


@pytest.mark.parametrize("config, message", [
    ({"split": "val"}, "chosen on dev, never on"),
    ({"split": "test"}, "chosen on dev, never on"),
    ({}, "selection reads the dev split"),
    ({"split": "train", "holdout": 0}, "selection reads the dev split"),
])
def test_selection_refuses_a_split_it_may_not_read(tmp_path, config, message):
    run = Run(tmp_path, {**config, "models": [{"name": "host"}, {"name": "BFR-C"}]}, ["host", "BFR-C"], {})
    with pytest.raises(ValueError, match=message):
        select(run)


def test_selection_refuses_a_run_whose_host_or_candidate_is_unfinished(tmp_path):
    """Run.load leaves a model with missing cells out; the host left out must not make BFR-C the baseline."""
    hand_made_run(tmp_path / "run", models=("host", "BFR-C", "BFR-L"))
    (cell_dir(tmp_path / "run", "snow", 2) / "host.json").unlink()
    run = Run.load(tmp_path / "run")
    run.config["split"] = "dev"
    assert run.models == ["BFR-C", "BFR-L"]
    with pytest.raises(ValueError, match="host lack cells"):
        select(run)


def test_a_run_without_candidates_is_an_error():
    with pytest.raises(ValueError, match="no candidate"):
        choose({}, {}, lambda best, m: (0.0, 0.0, 0.0))

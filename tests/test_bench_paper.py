"""The paper's Table 1 constants and the difficulty-profile comparison."""
from __future__ import annotations

import numpy as np
import pytest

from bfr.bench.paper import KITTI_C_TABLE1, PAPER_HOSTS, difficulty_profile, format_profile, paper_drops
from bfr.corrupt import names


def test_table1_transcription_reproduces_the_papers_averages():
    """The 20 rows average to the AP_cor the paper prints (67.53 MVX-Net, 73.65 Focals Conv-F), and
    their names are the kitti-c suite's."""
    rows = [v for k, v in KITTI_C_TABLE1.items() if k != "clean"]
    assert set(KITTI_C_TABLE1) - {"clean"} == set(names("kitti-c"))
    np.testing.assert_allclose(np.mean(rows, axis=0), [67.53, 73.65], atol=0.006)
    assert paper_drops("Focals Conv-F")["snow"] == pytest.approx(51.36)


def test_spearman_of_a_host_that_orders_like_focals_is_one():
    focals = paper_drops("Focals Conv-F")
    clean = 80.0
    same_order = {n: clean - 0.5 * d for n, d in focals.items()}  # half the drop, same ranks
    p = difficulty_profile(clean, same_order)
    assert p["spearman"]["Focals Conv-F"] == pytest.approx(1.0)
    reversed_order = {n: clean + 0.5 * d for n, d in focals.items()}
    assert difficulty_profile(clean, reversed_order)["spearman"]["Focals Conv-F"] == pytest.approx(-1.0)
    assert [r["name"] for r in p["rows"]][:3] == ["snow", "rain", "fog"]
    assert "Spearman" in format_profile(p) and format_profile(p).count("\n") == len(focals) + 2
    with pytest.raises(ValueError, match="fogg"):
        difficulty_profile(clean, {"fogg": 1.0})
    assert np.isnan(difficulty_profile(clean, {"snow": 1.0})["spearman"][PAPER_HOSTS[0]])


def test_profile_of_a_grid_folder(tmp_path, capsys):
    """Cells written as `bfr grid` writes them -> the printed and saved profile."""
    import json

    from bfr.bench.grid import PRIMARY_METRIC, cell_dir, print_profile

    def cell(corruption, severity, ap):
        folder = cell_dir(tmp_path, corruption, severity)
        folder.mkdir(parents=True)
        (folder / "host.json").write_text(json.dumps({"metrics": {PRIMARY_METRIC: ap}}))

    cell("clean", 0, 80.0)
    cell("snow", 2, 30.0)
    cell("fog", 2, 50.0)
    cell("crosstalk", 2, 79.0)
    cell("fog", 3, 10.0)  # another severity: not in the profile
    print_profile(tmp_path)
    saved = json.loads((tmp_path / "difficulty_profile.json").read_text())
    assert [(r["name"], r["drop"]) for r in saved["rows"]] == [("snow", 50.0), ("fog", 30.0), ("crosstalk", 1.0)]
    # the paper's drops: snow 51.36 > fog 40.84 > crosstalk 0.09 (Focals Conv-F): same order
    assert saved["spearman"]["Focals Conv-F"] == pytest.approx(1.0)
    assert "| snow | 50.00 | 51.30 | 51.36 |" in capsys.readouterr().out

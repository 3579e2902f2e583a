"""``bfr corrupt show``: the bird's-eye panels share the report's orientation and say what they show."""
from __future__ import annotations

import matplotlib

matplotlib.use("Agg")
from matplotlib.figure import Figure  # noqa: E402

from bfr.cli import main  # noqa: E402


def test_show_has_intensity_colour_bar_box_legend_and_labelled_bev_axes(kitti_fixture_root, tmp_path, monkeypatch):
    saved = []
    original = Figure.savefig

    def keep(fig, *args, **kwargs):
        saved.append(fig)
        return original(fig, *args, **kwargs)

    monkeypatch.setattr(Figure, "savefig", keep)
    out = tmp_path / "density.png"
    assert main(["corrupt", "show", "--data", str(kitti_fixture_root), "--frame", "000008", "--name", "density",
                 "--severity", "2", "--out", str(out), "--dpi", "30"]) == 0
    fig = saved[0]
    labels = [ax.get_ylabel() for ax in fig.axes]
    assert "intensity (reflectance, 0-1)" in labels  # the colour bar
    bev = [ax for ax in fig.axes if ax.get_xlabel() == "right (m)"]
    assert len(bev) == 2 and all(ax.get_ylabel() == "forward (m)" for ax in bev)
    legend = next(ax.get_legend() for ax in bev if ax.get_legend())
    assert [t.get_text() for t in legend.get_texts()] == ["ground-truth box"]
    # forward up, right to the right: the Cars of 000008 at camera x > 0 (right of the vehicle) plot at x > 0
    box_lines = [line for line in bev[0].get_lines() if line.get_color() == "red"]
    assert len(box_lines) == 6 and max(line.get_xdata().mean() for line in box_lines) > 5

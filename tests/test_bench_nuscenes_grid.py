"""``bfr grid`` / ``bfr report`` on a tiny generated nuScenes world with a test double of the host contract."""
from __future__ import annotations

import json
import re

import numpy as np
import pytest

pytest.importorskip("nuscenes.eval.detection.algo", reason="needs the optional nuscenes-devkit")

import bfr  # noqa: E402
from bfr.bench.grid import CLEAN, GridConfig, ModelSpec, cell_dir, run_grid  # noqa: E402
from bfr.bench.report import write_report  # noqa: E402
from bfr.config import CameraRepairConfig, RepairConfig  # noqa: E402
from bfr.data.layout import DataLayout, detect  # noqa: E402
from bfr.data.nuscenes import NuScenesDataset  # noqa: E402
from bfr.eval.nuscenes import NuScenesEvaluator, evaluate_frames, evaluate_nuscenes  # noqa: E402

from _nuscenes_host import GroundTruthHost, tiny_world  # noqa: E402
from _world import DATA_DIR  # noqa: E402

#: Two corruptions of the paper's Table 2 (one removes points, one only touches the images) and three
#: failures of Table 3 (one at severity 6: all six views dropped).
C_NAMES = ["fov_lost", "gaussian_c"]
R_NAMES = ["beam_reduction", "camera_view_drop", "object_failure"]


@pytest.fixture(scope="module")
def world(tmp_path_factory):
    root = tmp_path_factory.mktemp("nuscenes_grid")
    data = tiny_world(root / "data")
    repaired = bfr.attach(GroundTruthHost(), RepairConfig(camera=CameraRepairConfig(
        boundary="img_neck", channels=[4], bottleneck=8, groups=4)))
    repaired.save_repair(root / "identity")
    return root, data


def models(root):
    """The host, its identity-repaired copy and a host with another jitter (a baseline)."""
    return {"host": GroundTruthHost(), "ident": bfr.load_repair(GroundTruthHost(), root / "identity"),
            "moved": GroundTruthHost(jitter=1.2)}


def config(world, suite, names, out) -> GridConfig:
    root, data = world
    specs = [ModelSpec("host"), ModelSpec("ident", repair=str(root / "identity")),
             ModelSpec("moved", host="jitter-1.2")]
    return GridConfig(host="test-double", models=specs, data=str(data), suite=suite, corruptions=names, out=str(out),
                      batch_size=3)


@pytest.fixture(scope="module")
def runs(world):
    root, _ = world
    out = {}
    for suite, names in (("nuscenes-c", C_NAMES), ("nuscenes-r", R_NAMES)):
        cfg = config(world, suite, names, root / suite)
        run_grid(cfg, progress=False, models=models(root))
        out[suite] = cfg
    return out


def read(path):
    return json.loads(path.read_text())


def cell_files(cfg, corruption, severity):
    folder = cell_dir(cfg.out, corruption, severity)
    return {m: read(folder / f"{m}.json") for m in ("host", "ident", "moved")}


def test_grid_detects_the_format_and_runs_the_tables_cells(runs, world):
    spec = read(world[0] / "nuscenes-r" / "grid.json")
    assert spec["config"]["format"] == "nuscenes" and spec["config"]["version"] == "v1.0-bfr-sim"
    assert spec["config"]["classes"] == []  # the classes with ground truth
    # Table 3's settings: all six views dropped, the other failures at their one setting
    assert spec["cells"] == [[CLEAN, 0], ["beam_reduction", 1], ["camera_view_drop", 6], ["object_failure", 1]]
    spec_c = read(world[0] / "nuscenes-c" / "grid.json")
    assert spec_c["cells"] == [[CLEAN, 0], ["fov_lost", 2], ["gaussian_c", 2]]
    assert detect(world[1]) == DataLayout("nuscenes", "v1.0-bfr-sim")


def test_identity_repair_gives_identical_cells_and_corruptions_change_scores(runs):
    for cfg in runs.values():
        for corruption, severity in cfg.cells():
            files = cell_files(cfg, corruption, severity)
            assert files["ident"]["detections"] == files["host"]["detections"]
            assert files["ident"]["metrics"] == files["host"]["metrics"]
            assert files["host"]["frame_ids"] == files["moved"]["frame_ids"] and len(files["host"]["frame_ids"]) == 4
    clean = cell_files(runs["nuscenes-c"], CLEAN, 0)["host"]["metrics"]["mean_ap"]
    fov = cell_files(runs["nuscenes-c"], "fov_lost", 2)["host"]["metrics"]["mean_ap"]
    beams = cell_files(runs["nuscenes-r"], "beam_reduction", 1)["host"]
    assert fov < clean - 0.1  # the points behind the sensor are gone, and with them those detections
    assert sum(len(d) for d in beams["detections"]) < \
        sum(len(d) for d in cell_files(runs["nuscenes-r"], CLEAN, 0)["host"]["detections"])
    # the camera term of the double's scores sees the dropped views
    views = cell_files(runs["nuscenes-r"], "camera_view_drop", 6)["host"]["detections"]
    clean_dets = cell_files(runs["nuscenes-r"], CLEAN, 0)["host"]["detections"]
    assert [b["detection_score"] for d in views for b in d] != [b["detection_score"] for d in clean_dets for b in d]


def test_clean_cell_is_what_evaluate_frames_gives(runs, world):
    ds = NuScenesDataset(world[1], "v1.0-bfr-sim", split="val")
    frames = [ds[i] for i in range(len(ds))]
    host = GroundTruthHost()
    direct = evaluate_frames(frames, host.predict(host.preprocess(frames)))
    stored = cell_files(runs["nuscenes-c"], CLEAN, 0)["host"]["metrics"]
    assert stored["mean_ap"] == direct["mean_ap"] and stored["nd_score"] == direct["nd_score"]
    assert stored["mean_dist_aps"] == direct["mean_dist_aps"]
    assert 0 < direct["mean_ap"] <= 1


def test_resume_skips_done_cells_and_recomputes_removed_ones(runs, world):
    cfg = runs["nuscenes-r"]
    target = cell_dir(cfg.out, "object_failure", 1) / "moved.json"
    untouched = cell_dir(cfg.out, "beam_reduction", 1) / "host.json"
    before = {k: v for k, v in read(target).items() if k != "seconds"}
    stamp = untouched.stat().st_mtime_ns
    target.unlink()
    run_grid(cfg, progress=False, models=models(world[0]))
    assert {k: v for k, v in read(target).items() if k != "seconds"} == before
    assert untouched.stat().st_mtime_ns == stamp


def test_evaluator_matches_the_devkit_on_all_and_on_resampled_samples(runs):
    folder = cell_dir(runs["nuscenes-c"].out, CLEAN, 0)
    gt_file, record = read(folder / "gt.json"), read(folder / "moved.json")
    ids = gt_file["frame_ids"]
    gt = {i: g["boxes"] for i, g in zip(ids, gt_file["gt"])}
    pred = dict(zip(ids, record["detections"]))
    ego = {i: g["ego"] for i, g in zip(ids, gt_file["gt"])}
    classes = sorted({b["detection_name"] for rows in gt.values() for b in rows})
    ev = NuScenesEvaluator(gt, pred, ego_positions=ego, classes=classes)
    full = evaluate_nuscenes(gt, pred, ego_positions=ego, classes=classes)
    ours = ev.metrics()
    assert ours["mean_ap"] == pytest.approx(full["mean_ap"], abs=1e-12)
    assert ours["nd_score"] == pytest.approx(full["nd_score"], abs=1e-12)
    # a resample: sample 0 twice, sample 1 never, the others once, against the devkit on that sample set
    weights = np.array([2, 0, 1, 1])
    expanded = [(f"{t}#{k}", t) for t, w in zip(ids, weights) for k in range(w)]
    devkit = evaluate_nuscenes({n: gt[t] for n, t in expanded}, {n: pred[t] for n, t in expanded},
                               ego_positions={n: ego[t] for n, t in expanded}, classes=classes)
    resampled = ev.metrics(weights)
    assert resampled["mean_ap"] == pytest.approx(devkit["mean_ap"], abs=1e-12)
    assert resampled["nd_score"] == pytest.approx(devkit["nd_score"], abs=1e-12)
    assert resampled["mean_ap"] != pytest.approx(ours["mean_ap"], abs=1e-6)  # the resample changes the score


@pytest.fixture(scope="module")
def reports(runs):
    return {suite: write_report(cfg.out, bootstrap=20, progress=False) for suite, cfg in runs.items()}


def paper_table(label: str) -> str:
    text = (DATA_DIR / "paper" / "tables.tex").read_text()
    start = text.index(f"\\label{{{label}}}")
    return text[start:text.index("\\end{tabular}", start)]


def test_table2_rce_and_rows_from_the_cell_files(runs, reports):
    cfg = runs["nuscenes-c"]
    report = read(reports["nuscenes-c"] / "report.json")
    assert report["table"] == "2"
    for m in ("host", "moved"):
        for metric in ("mean_ap", "nd_score"):
            clean = 100 * cell_files(cfg, CLEAN, 0)[m]["metrics"][metric]
            per = [100 * cell_files(cfg, c, 2)[m]["metrics"][metric] for c in C_NAMES]
            cor = sum(per) / len(per)
            got = report["summary"][m]
            assert got[f"clean/{metric}"] == pytest.approx(clean, abs=1e-9)
            assert got[f"cor/{metric}"] == pytest.approx(cor, abs=1e-9)
            assert got[f"rce/{metric}"] == pytest.approx(100 * (clean - cor) / clean, abs=1e-9)
    table = (reports["nuscenes-c"] / "table.md").read_text()
    rows = [r.split("|")[1:3] for r in table.splitlines()[2:]]
    assert [(g.strip(), n.strip()) for g, n in rows] == [
        ("", "None (clean)"), ("Sensor", "FOV Lost"), ("", "Gaussian (C)"),
        ("", "Average of 2 of 21 corruptions"), ("", "RCE (%)")]
    host_clean = f"{100 * cell_files(cfg, CLEAN, 0)['host']['metrics']['mean_ap']:.2f}"
    assert host_clean in table.splitlines()[2]
    tex = (reports["nuscenes-c"] / "table.tex").read_text()
    assert "\\multirow{2}{*}{\\textbf{Sensor}} & FOV Lost" in tex
    assert tex.count("\\midrule") == 3  # header, clean, Sensor


def test_table2_names_are_the_papers_rows():
    from bfr.bench.nuscenes_report import label
    from bfr.bench.paper import NUSCENES_C_TABLE2

    body = paper_table("tab:bfr-nuscc")
    body = body[:body.index("\\textbf{Average}")]  # the corruption rows only
    rows = re.findall(r"^\s*(?:\\multirow\{\d+\}\{\*\}\{\\textbf\{(\w+)\}\})?\s*& ([^&]+?) &", body, re.M)
    groups, current = {}, None
    for group, name in rows:
        current = group or current
        if current:
            groups.setdefault(current, []).append(name.strip())
    assert groups == {g: [label(c) for c in names] for g, names in NUSCENES_C_TABLE2.items()}
    assert sum(len(v) for v in groups.values()) == 21


def test_table3_ratio_from_the_cell_files_and_zero_deltas_of_the_identity(runs, reports):
    cfg = runs["nuscenes-r"]
    report = read(reports["nuscenes-r"] / "report.json")
    assert report["table"] == "3"
    settings = {"beam_reduction": 1, "camera_view_drop": 6, "object_failure": 1}
    for m in ("host", "moved"):
        for metric in ("mean_ap", "nd_score"):
            clean = 100 * cell_files(cfg, CLEAN, 0)[m]["metrics"][metric]
            failures = [100 * cell_files(cfg, c, s)[m]["metrics"][metric] for c, s in settings.items()]
            ratio = sum(100 * f / clean for f in failures) / len(failures)
            assert report["summary"][m][f"ratio/{metric}"] == pytest.approx(ratio, abs=1e-9)
            assert report["summary"][m][f"mean/{metric}"] == pytest.approx(sum(failures) / 3, abs=1e-9)
    for key, triple in report["deltas"]["ident"].items():
        assert triple == [0.0, 0.0, 0.0], key
    for key, (delta, lo, hi) in report["deltas"]["moved"].items():
        assert delta == pytest.approx(report["summary"]["moved"][key] - report["summary"]["host"][key], abs=1e-9)
        assert lo <= delta + 1e-9 and delta - 1e-9 <= hi
    assert any(hi > lo for _, lo, hi in report["deltas"]["moved"].values())
    table = (reports["nuscenes-r"] / "table.md").read_text().splitlines()
    assert [r.split("|")[1].strip() for r in table[2:]] == ["host", "ident", "moved"]
    head = table[0]
    for column in ("Clean mAP", "Perf. ratio (R) NDS", "Beam reduction (4 beams) mAP", "View drop (6 drops) NDS",
                   "Object failure (rate 0.5) mAP"):
        assert column in head
    assert head.index("Beam reduction") < head.index("Object failure") < head.index("View drop")
    tex = (reports["nuscenes-r"] / "table.tex").read_text()
    assert "\\multicolumn{4}{c}{LiDAR failures} & \\multicolumn{2}{c}{Camera failures}" in tex


def test_format_detection_and_errors(tmp_path, kitti_fixture_root, world):
    assert detect(kitti_fixture_root) == DataLayout("kitti")
    layout = tmp_path / "release"
    for version in ("v1.0-mini", "v1.0-trainval"):
        (layout / version).mkdir(parents=True)
        (layout / version / "sample.json").write_text("[]")
    with pytest.raises(ValueError, match=r"several nuScenes releases \['v1.0-mini', 'v1.0-trainval'\].*--version"):
        detect(layout, version_flag="--version")  # no manifest: from the layout
    assert detect(layout, version="v1.0-mini") == DataLayout("nuscenes", "v1.0-mini")
    assert detect(layout, format="kitti") == DataLayout("kitti")
    cfg = config(world, "nuscenes-c", C_NAMES, tmp_path / "run")
    with pytest.raises(ValueError, match="--kittic"):
        run_grid(GridConfig(**{**cfg.__dict__, "kittic": str(kitti_fixture_root)}), progress=False,
                 models=models(world[0]))
    # a KITTI grid's recorded configuration keeps the keys it always had
    kitti = GridConfig(host="h", models=[ModelSpec("host")], data=str(kitti_fixture_root))
    assert "format" not in kitti.to_dict() and "version" not in kitti.to_dict()


def test_shards_give_the_same_cells_and_changed_data_is_refused(runs, world, tmp_path):
    import dataclasses
    import os
    import shutil

    data = shutil.copytree(world[1], tmp_path / "data")
    single = runs["nuscenes-r"]
    sharded = dataclasses.replace(config(world, "nuscenes-r", R_NAMES, tmp_path / "run"), data=str(data))
    for i in range(2):
        run_grid(sharded, shard=(i, 2), progress=False, models=models(world[0]))
    for corruption, severity in single.cells():
        for m, record in cell_files(sharded, corruption, severity).items():
            theirs = cell_files(single, corruption, severity)[m]
            assert record["detections"] == theirs["detections"] and record["metrics"] == theirs["metrics"]
    table = data / "v1.0-bfr-sim" / "sample_annotation.json"
    os.utime(table, ns=(table.stat().st_atime_ns, table.stat().st_mtime_ns + 10**9))
    with pytest.raises(ValueError, match="data fingerprint"):
        run_grid(sharded, progress=False, models=models(world[0]))


def test_report_refuses_the_kitti_figure_options(runs):
    with pytest.raises(ValueError, match="bird's-eye"):
        write_report(runs["nuscenes-r"].out, bootstrap=2, qualitative="ident", progress=False)


def test_dev_selection_reads_mapcor_from_the_cell_files_and_refuses_nuscenes_r(runs):
    from bfr.bench.load import Run
    from bfr.bench.select import select

    cfg = runs["nuscenes-c"]
    run = Run.load(cfg.out)
    run.config["split"] = "dev"
    result = select(run, n=50)
    rows = {r["name"]: r for r in result["rows"]}
    corrupted = [cell for cell in cfg.cells() if cell[0] != CLEAN]
    for name in ("ident", "moved"):
        want = np.mean([100 * cell_files(cfg, *cell)[name]["metrics"]["mean_ap"] for cell in corrupted])
        assert rows[name]["robust"] == pytest.approx(want)
        assert rows[name]["clean"] == pytest.approx(100 * cell_files(cfg, CLEAN, 0)[name]["metrics"]["mean_ap"])
    # the 1.2 m jitter costs every cell: the identity repair (the host's own boxes) wins outright
    assert result["chosen"] == "ident" and not rows["moved"]["tie"] and rows["moved"]["hi"] < 0
    r_run = Run.load(runs["nuscenes-r"].out)
    r_run.config["split"] = "dev"
    with pytest.raises(ValueError, match="nuscenes-r"):
        select(r_run)

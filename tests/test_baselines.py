"""The baselines BFR is weighed against: full fine-tuning (``bfr finetune``) and Tent in the grid."""
from __future__ import annotations

import dataclasses
import json

import numpy as np
import pytest
import torch
from safetensors.torch import load_file

from bfr.models.checkpoint import load_host
from bfr.runs import latest_checkpoint
from bfr.training.finetune import FinetuneConfig, finetune_host


def finetune_config(tiny_world, out, **kw) -> FinetuneConfig:
    data, host_dir = tiny_world
    base = dict(host=str(host_dir), data=str(data), out=str(out), epochs=2, batch_size=2, threads=1,
                camera_p=1.0, lidar_p=1.0)
    return FinetuneConfig(**{**base, **kw})


def test_finetune_trains_every_host_parameter_and_resumes_bit_identically(tiny_world, tmp_path):
    _, host_dir = tiny_world
    source = load_file(str(host_dir / "host.safetensors"))
    finetune_host(finetune_config(tiny_world, tmp_path / "whole"), resume=False)
    finetune_host(finetune_config(tiny_world, tmp_path / "split", epochs=1), resume=False)
    finetune_host(finetune_config(tiny_world, tmp_path / "split"), resume=True)

    whole, split = latest_checkpoint(tmp_path / "whole"), latest_checkpoint(tmp_path / "split")
    assert whole.name == split.name == "epoch_002"
    a, b = load_file(str(whole / "host.safetensors")), load_file(str(split / "host.safetensors"))
    assert a.keys() == b.keys() == source.keys()
    assert all(torch.equal(a[k], b[k]) for k in a)  # the resumed run is the uninterrupted one, bit for bit
    # every weight tensor and the BatchNorm statistics (train mode) moved away from the source host
    moved = {k for k in a if not torch.equal(a[k], source[k])}
    weights = {n for n, _ in load_host(host_dir).named_parameters()}
    assert weights <= moved
    assert any(k.endswith("running_mean") for k in moved)

    # a normal host checkpoint that records where it came from and how it was made
    host = load_host(whole)
    assert all(torch.equal(host.state_dict()[k], a[k]) for k in a)
    meta = json.loads((whole / "host.json").read_text())
    assert meta["finetuned_from"]["host"] == str(host_dir)
    assert meta["finetune_config"]["lr"] == 2e-4 and meta["epoch"] == 2
    assert meta["trainable_parameters"] == sum(p.numel() for p in host.parameters())
    state = json.loads((whole / "state.json").read_text())
    assert state["history"][0]["peak_rss_mb"] > 0 and state["config"]["camera_p"] == 1.0
    record = state["history"][0]
    assert 0 < record["cpu_seconds"] and record["cpu_seconds"] < 4 * record["seconds"] + 1  # the process's CPU time
    untouched = load_file(str(host_dir / "host.safetensors"))
    assert all(torch.equal(untouched[k], v) for k, v in source.items())  # the source host is not written


def test_finetune_refuses_to_resume_another_configuration(tiny_world, tmp_path):
    finetune_host(finetune_config(tiny_world, tmp_path / "run", epochs=1, max_steps=1), resume=False)
    with pytest.raises(ValueError, match="cannot resume.*lr"):
        finetune_host(finetune_config(tiny_world, tmp_path / "run", lr=1e-3), resume=True)


def test_finetune_flags_match_the_repair_flags():
    """Every sampler / frames / schedule flag of `bfr repair` exists in `bfr finetune` with the same default."""
    from bfr.cli import build_parser
    from bfr.training.corrupted import CorruptedTrainingConfig

    parser = build_parser()
    commands = parser._subparsers._group_actions[0].choices
    shared = [f.name for f in dataclasses.fields(CorruptedTrainingConfig) if f.name != "out"]
    repair = vars(parser.parse_args(["repair", "--host", "H", "--data", "D"]))
    finetune = vars(parser.parse_args(["finetune", "--host", "H", "--data", "D"]))
    assert {k: repair[k] for k in shared} == {k: finetune[k] for k in shared}
    assert (finetune["camera_p"], finetune["compose_p"], finetune["lidar_p"], finetune["severities"]) == \
        (0.8, 0.3, 0.5, (1, 2, 3))
    assert "--lr " in commands["finetune"].format_help() and finetune["lr"] == 2e-4


# --- Tent ------------------------------------------------------------------------------------------


def test_tent_step_follows_the_entropy_gradient_and_moves_only_norm_affine_params(tiny_world):
    """The first Adam step is -lr g / (|g| + eps) for the gradient g of the heatmap's binary entropy
    under batch statistics (computed here from the formula, on a host in train mode); it lowers the
    entropy of that batch and changes nothing but the normalization layers' affine parameters."""
    from bfr.baselines.tent import Tent, heatmap_entropy, norm_layers
    from bfr.data.kitti import KittiDataset

    data, host_dir = tiny_world
    frames = [KittiDataset(data, split="val")[i] for i in range(2)]
    reference = load_host(host_dir).train()  # train mode: BatchNorm normalizes with the batch's statistics
    norms = norm_layers(reference)
    affine = {f"{n}.{k}": p for n, m in reference.named_modules() if any(m is x for x in norms)
              for k, p in (("weight", m.weight), ("bias", m.bias))}
    batch = reference.preprocess(frames)
    p = torch.sigmoid(reference(batch)["heatmap"].double())
    entropy = -(p * torch.log(p) + (1 - p) * torch.log1p(-p)).mean()
    grads = dict(zip(affine, torch.autograd.grad(entropy, list(affine.values()), allow_unused=True)))
    # layers the heatmap does not depend on (the regression branch) get no gradient and no update
    moving = {k for k, g in grads.items() if g is not None and bool(g.abs().max() > 0)}
    assert moving and len(moving) > len(affine) // 2

    tent = Tent(load_host(host_dir), lr=1e-3)
    before = {k: v.clone() for k, v in tent.host.state_dict().items()}
    _, measured = tent.adapt(batch)
    assert float(measured) == pytest.approx(float(entropy.detach()), rel=1e-5)
    after = tent.host.state_dict()
    # only the affine parameters of the normalization layers moved (convolutions, heads: untouched)
    assert {k for k in after if not torch.equal(after[k], before[k])} == moving
    for k in moving:
        g = grads[k].float()
        strong = g.abs() > 1e-6
        expected = -1e-3 * g / (g.abs() + 1e-8)  # Adam's bias-corrected first step
        assert torch.allclose((after[k] - before[k])[strong], expected[strong], atol=2e-6), k
    with torch.no_grad():
        assert float(heatmap_entropy(tent.host(batch)["heatmap"])) < float(measured)


def test_tent_carries_over_within_a_stream_and_resets_between_streams(tiny_world):
    from bfr.baselines.tent import Tent
    from bfr.data.kitti import KittiDataset

    data, host_dir = tiny_world
    frames = KittiDataset(data, split="val")
    tent = Tent(load_host(host_dir))
    a, b = tent.preprocess([frames[0]]), tent.preprocess([frames[1]])
    first = tent.adapt(b)[0]["heatmap"]
    tent.adapt(a)
    carried = tent.adapt(b)[0]["heatmap"]  # after two updates
    tent.reset()
    again = tent.adapt(b)[0]["heatmap"]
    fresh = Tent(load_host(host_dir)).adapt(b)[0]["heatmap"]
    assert torch.equal(first, again) and torch.equal(again, fresh)
    assert not torch.equal(carried, first)
    # predict decodes the forward it adapts on: the detections of the reset state's first batch
    tent.reset()
    detections = tent.predict(b)
    expected = load_host(host_dir).detections(Tent(load_host(host_dir)).adapt(b)[0], b)
    assert detections[0].keys() == expected[0].keys()
    assert all(np.array_equal(detections[0][k], expected[0][k]) for k in expected[0])


# --- the grid: baselines and Tent on identical inputs ---------------------------------------------


def test_a_baseline_must_detect_the_host_classes(tiny_world, tmp_path):
    from bfr.bench.grid import GridConfig, model_specs, run_grid
    from bfr.models.base import HostConfig
    from bfr.models.checkpoint import build_host, save_host

    from _world import TINY_HOST

    data, host_dir = tiny_world
    other = save_host(build_host(HostConfig.from_dict({**TINY_HOST, "classes": ["Car", "Pedestrian"]})), tmp_path / "o")
    cfg = GridConfig(host=str(host_dir), models=model_specs([], [f"other={other}"]), data=str(data),
                     out=str(tmp_path / "r"))
    with pytest.raises(ValueError, match="other=.*detects \\['Car', 'Pedestrian'\\].*same classes"):
        run_grid(cfg, progress=False)
    with pytest.raises(ValueError, match="NAME=HOST_DIR"):
        model_specs([], [str(other)])


def test_grid_scores_baselines_and_tent_beside_the_host(tiny_world, tmp_path):
    from bfr.baselines.tent import TENT_LR, norm_layers
    from bfr.bench.grid import GridConfig, model_specs, run_grid
    from bfr.bench.layout import TENT, cell_dir
    from bfr.bench.provenance import grid_command
    from bfr.bench.report import write_report

    data, host_dir = tiny_world
    finetune_host(finetune_config(tiny_world, tmp_path / "ft", epochs=1, max_steps=1), resume=False)

    def grid(out, names, baselines=(f"self={host_dir}", f"ft={tmp_path / 'ft'}")):
        cfg = GridConfig(host=str(host_dir), models=model_specs([], baselines, TENT_LR), data=str(data),
                         severities=(2,), out=str(out), corruptions=names, batch_size=1)
        run_grid(cfg, progress=False)
        return cfg

    cfg = grid(tmp_path / "run", ["fog", "gaussian_c"])
    assert [m.name for m in cfg.models] == ["host", "self", "ft", TENT]
    for cell in ("clean_s0", "fog_s2", "gaussian_c_s2"):
        rows = {m: json.loads((tmp_path / "run" / "cells" / cell / f"{m}.json").read_text())
                for m in ("host", "self", "ft", TENT)}
        # the host passed as a baseline is the host row exactly; the others are other models
        assert rows["self"]["detections"] == rows["host"]["detections"]
        assert rows["self"]["metrics"] == rows["host"]["metrics"]
        assert rows["ft"]["detections"] != rows["host"]["detections"]
        assert rows[TENT]["detections"] != rows["host"]["detections"]
    host = load_host(host_dir)
    total = sum(p.numel() for p in host.parameters())
    affine = sum(p.numel() for m in norm_layers(host) for p in (m.weight, m.bias))
    params = {m: rows[m]["parameters"] for m in rows}
    assert params == {"host": {"trained": 0, "total": total}, "self": {"trained": total, "total": total},
                      "ft": {"trained": total, "total": total}, TENT: {"trained": affine, "total": total}}

    # Tent restarts from the host in every cell: gaussian_c after clean and fog equals it after clean only
    grid(tmp_path / "alone", ["gaussian_c"], baselines=())
    ours, alone = (json.loads((cell_dir(d, "gaussian_c", 2) / f"{TENT}.json").read_text())
                   for d in (tmp_path / "run", tmp_path / "alone"))
    assert ours["detections"] == alone["detections"] and ours["metrics"] == alone["metrics"]

    # a rerun resumes: nothing is recomputed
    stamp = (cell_dir(tmp_path / "run", "fog", 2) / f"{TENT}.json").stat().st_mtime_ns
    grid(tmp_path / "run", ["fog", "gaussian_c"])
    assert (cell_dir(tmp_path / "run", "fog", 2) / f"{TENT}.json").stat().st_mtime_ns == stamp

    # the report has their columns, their deltas and their parameter counts
    out = write_report(tmp_path / "run", bootstrap=10, progress=False)
    assert "| host | self | ft | Tent |" in (out / "table.md").read_text()
    lines = (out / "parameters.md").read_text().splitlines()
    assert f"| {TENT} | {affine:,d} | {total:,d} | {100 * affine / total:.2f}% |" in lines
    assert f"| ft | {total:,d} | {total:,d} | 100.00% |" in lines and f"| host | 0 | {total:,d} | 0.00% |" in lines
    report = json.loads((out / "report.json").read_text())
    assert report["deltas"]["self"]["ap_cor"] == [0.0, 0.0, 0.0] and set(report["deltas"]) == {"self", "ft", TENT}
    command = grid_command(json.loads((tmp_path / "run" / "grid.json").read_text())["config"])
    assert f"--baseline 'ft={tmp_path / 'ft'}'" in command or f"--baseline ft={tmp_path / 'ft'}" in command
    assert f"--tent --tent-lr {TENT_LR}" in command


def test_grid_scores_a_repair_adapted_by_tent_beside_the_repair_and_tent(tmp_path, kitti_fixture_root):
    """``--tent-with BFR-CL`` adds model BFR-CL+Tent: the repair as trained with Tent adapting the host's norms,
    other detections than the repair alone and than Tent alone; its adapted parameters are the host's norm
    affine ones; the bad names are refused."""
    from bfr.baselines.tent import TENT_LR, norm_layers
    from bfr.bench.grid import GridConfig, model_specs, run_grid
    from bfr.bench.layout import TENT

    from _world import fixture_dataset, identity_and_perturbed_repairs

    data = fixture_dataset(kitti_fixture_root, tmp_path / "data")
    host_dir = identity_and_perturbed_repairs(tmp_path)
    specs = model_specs([f"BFR-CL={tmp_path / 'perturbed'}"], (), TENT_LR, ["BFR-CL"])
    assert [(s.name, s.tent_lr is not None) for s in specs] == [
        ("host", False), ("BFR-CL", False), (TENT, True), (f"BFR-CL+{TENT}", True)]
    cfg = GridConfig(host=str(host_dir), models=specs, data=str(data), severities=(2,), out=str(tmp_path / "run"),
                     corruptions=["fog"], batch_size=1)
    run_grid(cfg, progress=False)
    rows = {m: json.loads((tmp_path / "run" / "cells" / "fog_s2" / f"{m}.json").read_text())
            for m in ("BFR-CL", TENT, f"BFR-CL+{TENT}")}
    both = rows[f"BFR-CL+{TENT}"]
    assert both["detections"] != rows["BFR-CL"]["detections"] and both["detections"] != rows[TENT]["detections"]
    affine = sum(p.numel() for m in norm_layers(load_host(host_dir)) for p in (m.weight, m.bias))
    assert both["parameters"]["trained"] == affine
    with pytest.raises(ValueError, match="no repair of that name"):
        model_specs([f"BFR-CL={tmp_path / 'perturbed'}"], (), TENT_LR, ["BFR-L"])
    with pytest.raises(ValueError, match="give --tent as well"):
        model_specs([f"BFR-CL={tmp_path / 'perturbed'}"], (), None, ["BFR-CL"])


def test_tent_on_a_repaired_host_adapts_the_host_norms_only(tiny_world):
    """Tent on a repaired host: one step moves affine parameters of the frozen host's normalization layers
    (its copy), none of the repair's parameters, and none of the host's other weights."""
    import bfr
    from bfr.baselines.tent import Tent
    from bfr.data.kitti import KittiDataset
    from bfr.host.recipes import recipe_for_host
    from bfr.models.checkpoint import load_host

    data, host_dir = tiny_world
    repaired = bfr.attach(load_host(host_dir), recipe_for_host(load_host(host_dir), "cl", bottleneck=8))
    with torch.no_grad():
        for branch in repaired.branches:
            for p in branch.module.parameters():
                p.add_(0.1 * torch.randn_like(p))
    before = {k: v.clone() for k, v in repaired.state_dict().items()}
    norm_names = {f"host.{name}.{p}" for name, m in repaired.host.named_modules()
                  if isinstance(m, (torch.nn.BatchNorm1d, torch.nn.BatchNorm2d)) for p in ("weight", "bias")}
    tent = Tent(repaired)
    frames = [KittiDataset(data, split="train")[i] for i in range(2)]
    tent.predict(tent.preprocess(frames))
    after = repaired.state_dict()
    moved = {k for k in after if k in before and not torch.equal(before[k], after[k])}
    assert moved and moved <= norm_names, sorted(moved - norm_names)[:5]

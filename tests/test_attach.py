"""The attach API: selectors, freezing, exact identity, detach, save / load."""
from __future__ import annotations

import copy
import json

import pytest
import torch

import bfr
from bfr.attach import compare_outputs
from bfr.host.selectors import Selector, SelectorError
from bfr.host.toy import ToyFusionHost, toy_batch
from bfr.repair.losses import camera_residual_loss
from bfr.sparse import SparseTensor

FPN = [16, 16, 8]


def camera(boundary: str, channels: list[int]) -> bfr.RepairConfig:
    return bfr.RepairConfig(camera=bfr.CameraRepairConfig(boundary, channels, bottleneck=16, groups=4))


SELECTORS = {
    "tuple, every level": ("img_neck", FPN),
    "tuple, chosen levels": ("img_neck[0,2]", [FPN[0], FPN[2]]),
    "dict entry": ("backbone_3d.semseg['layer1_feat2d']", [8]),
    "positional input (pre-hook)": ("pts_bbox_head.transformer:input[1]", [FPN[0]]),
}


def snapshot(module: torch.nn.Module) -> dict[str, torch.Tensor]:
    return {k: v.detach().clone() for k, v in module.state_dict().items()}


def assert_same_state(a: dict[str, torch.Tensor], b: dict[str, torch.Tensor]) -> None:
    assert a.keys() == b.keys()
    for k in a:
        assert a[k].dtype == b[k].dtype and torch.equal(a[k], b[k]), k


def perturb(repaired: bfr.RepairedHost) -> None:
    """Make the repair non-trivial (as training would)."""
    torch.manual_seed(1)
    with torch.no_grad():
        for p in repaired.trainable_parameters():
            p.add_(0.1 * torch.randn_like(p))


@pytest.mark.parametrize("kind", list(SELECTORS))
def test_identity_at_init_for_every_selector_kind(kind, attach_at_identity, assert_live):
    repaired, batch, ref = attach_at_identity(camera(*SELECTORS[kind]))
    report = repaired.verify_identity(batch)
    assert report.ok and report.tensors == 2
    with torch.no_grad():
        out = repaired(batch)
    assert all(torch.equal(ref[k], out[k]) for k in ref)
    # The boundary really is live: a non-zero repair changes the output.
    perturb(repaired)
    assert_live(repaired, batch, ref)


def test_selector_reads_sparse_and_tuple_first_element_without_touching_indices():
    sel = Selector.parse("backbone_3d.conv3[0]")
    feats = torch.randn(5, 3)
    idx = torch.randint(0, 9, (5, 3), dtype=torch.int32)
    value = (SparseTensor(feats, idx, (9, 9), 1), {"extra": 1})
    (leaf,) = sel.leaves(value)
    assert leaf.features is feats
    new = sel.replace(value, [leaf.replace_feature(feats * 2)])
    assert new[1] == {"extra": 1} and new[0].indices is idx
    assert torch.equal(new[0].features, feats * 2)
    assert value[0].features is feats  # the input container is not mutated


def test_selector_parsing_and_errors(toy_host):
    s = Selector.parse("pts_bbox_head.transformer:input[0,1]")
    assert (s.path, s.on_input, s.keys) == ("pts_bbox_head.transformer", True, ((0, 1),))
    assert Selector.parse("a.b['k']").keys == ("k",)
    assert Selector.parse(":input[0]['points']").keys == (0, "points")
    for bad in ("img_neck:output", "img_neck[a]", "img_neck[0]x", "m[0,1][2]"):
        with pytest.raises(SelectorError):
            Selector.parse(bad)
    host = toy_host()
    with pytest.raises(SelectorError, match="img_neck"):
        bfr.attach(host, camera("img_nek", FPN))
    # Attaching failed: the host is left as it was.
    assert all(p.requires_grad for p in host.parameters())
    batch = toy_batch(host)
    with pytest.raises(SelectorError, match=r"valid indices are 0\.\.2"):
        bfr.attach(host, camera("img_neck[0,5]", [16, 8]), check_identity=batch)
    host = toy_host()
    with pytest.raises(SelectorError, match="'layer1_feat2d'"):
        bfr.attach(host, camera("backbone_3d.semseg['layer2']", [8]), check_identity=batch)
    host = toy_host()
    with pytest.raises(ValueError, match=r"configured for 2 level"):
        bfr.attach(host, camera("img_neck", [16, 16]), check_identity=batch)


def test_training_changes_only_the_repair(toy_host):
    host = toy_host()
    before = snapshot(host)
    batch = toy_batch(host)
    with torch.no_grad():
        ref = host(batch)
    prefix: list[torch.Tensor] = []
    host.img_backbone.register_forward_hook(lambda m, a, out: prefix.extend(out))
    repaired = bfr.attach(host, camera("img_neck", FPN))
    repaired.train()
    assert all(not m.training for m in host.modules() if isinstance(m, torch.nn.BatchNorm2d))
    assert repaired.repairs.training
    repair_before = {k: v.clone() for k, v in repaired.repairs.state_dict().items()}
    opt = torch.optim.AdamW(repaired.trainable_parameters(), lr=1e-2)
    for step in range(4):
        prefix.clear()
        loss = repaired.loss(toy_batch(host, seed=step))
        opt.zero_grad()
        loss.backward()
        opt.step()
    assert prefix and all(t.grad_fn is None for t in prefix)  # the frozen prefix built no graph
    assert all(p.grad is None for p in host.parameters())
    assert all(not p.requires_grad for p in host.parameters())
    assert_same_state(before, snapshot(host))  # parameters and BatchNorm statistics, byte for byte
    after = repaired.repairs.state_dict()
    assert any(not torch.equal(repair_before[k], after[k]) for k in after)
    repaired.eval()
    with torch.no_grad():
        out = repaired(batch)
    assert not torch.equal(out["heatmap"], ref["heatmap"])


def test_disabled_and_detach_restore_the_bare_host(toy_host):
    host = toy_host()
    host.img_backbone.stem[0].weight.requires_grad_(True)
    flags = {n: p.requires_grad for n, p in host.named_parameters()}
    before = snapshot(host)
    batch = toy_batch(host)
    with torch.no_grad():
        ref = host(batch)
    repaired = bfr.attach(host, camera("img_neck", FPN))
    perturb(repaired)
    with torch.no_grad(), repaired.disabled():
        bare = repaired(batch)
    assert torch.equal(bare["heatmap"], ref["heatmap"])
    back = repaired.detach()
    assert back is host
    assert_same_state(before, snapshot(back))
    assert {n: p.requires_grad for n, p in back.named_parameters()} == flags
    with torch.no_grad():
        out = back(batch)
    assert all(torch.equal(ref[k], out[k]) for k in ref)


def test_print_trainable_parameters(capsys, toy_host):
    host = toy_host()
    repaired = bfr.attach(host, camera("img_neck", FPN))
    line = repaired.print_trainable_parameters()
    t = sum(p.numel() for p in repaired.repairs.parameters())
    n = t + sum(p.numel() for p in host.parameters())
    assert line == f"trainable params: {t:,d} || all params: {n:,d} || trainable%: {100 * t / n:.4f}"
    assert capsys.readouterr().out.strip() == line


@pytest.mark.parametrize("channels, bottleneck, expected_m, tol", [
    ([16], 64, 0.039, 0.0005),        # Focals Conv-F compact 16 -> 64 instance (paper Table 5)
    ([256, 256], 64, 0.14, 0.005),    # MoME, two 256-channel levels
    ([256] * 5, 64, 0.35, 0.005),     # MVX-Net, five FPN levels
])
def test_parameter_increments_match_paper_table5(channels, bottleneck, expected_m, tol):
    n = sum(p.numel() for p in bfr.CameraRepair(channels, bottleneck).parameters())
    # Hand count per level: 1x1 (c*b + b) + GN (2b) + 3x3 (9 b^2 + b) + GN (2b) + 1x1 (b*c + c) + gamma (c).
    by_hand = sum(c * bottleneck + bottleneck + 2 * bottleneck + 9 * bottleneck**2 + bottleneck
                  + 2 * bottleneck + bottleneck * c + c + c for c in channels)
    assert n == by_hand
    assert abs(n / 1e6 - expected_m) <= tol


def test_camera_residual_loss_matches_eq8():
    deltas = [torch.full((4, 2, 3, 3), 2.0), torch.full((4, 1, 2, 2), 1.0)]  # 2 samples x 2 views
    deltas[0][2:] = 3.0  # sample 1
    clean = torch.tensor([True, False])
    loss = camera_residual_loss(deltas, clean, weight=0.5)
    # Sample 0 is clean: mean(2^2) + mean(1^2) = 5; sample 1 is masked out; batch mean = 2.5; x 0.5.
    assert loss.item() == pytest.approx(1.25)
    assert camera_residual_loss(deltas, torch.tensor([True, True]), 1.0).item() == \
        pytest.approx((5 + 10) / 2)


def test_camera_residual_loss_relative_divides_by_feature_energy():
    deltas = [torch.full((2, 2, 3, 3), 2.0), torch.full((2, 1, 2, 2), 1.0)]  # 2 samples x 1 view
    energies = [torch.tensor([4.0, 1.0]), torch.tensor([0.5, 1.0])]
    loss = camera_residual_loss(deltas, torch.tensor([True, True]), 1.0, energies)
    # Sample 0: 4 / 4 + 1 / 0.5 = 3; sample 1: 4 / 1 + 1 / 1 = 5; batch mean 4.
    assert loss.item() == pytest.approx(4.0)
    # Scaling the features and the residuals together leaves the relative anchor unchanged.
    scaled = camera_residual_loss([3 * d for d in deltas], torch.tensor([True, True]), 1.0,
                                  [9 * e for e in energies])
    assert scaled.item() == pytest.approx(4.0)


def test_camera_repair_records_feature_energy(toy_host):
    host = toy_host()
    repaired = bfr.attach(host, camera("img_neck", FPN))
    levels = []
    hook = host.img_neck.register_forward_hook(lambda m, i, o: levels.extend(o))
    with torch.no_grad():
        repaired(toy_batch(host))
    hook.remove()
    energies = repaired.repairs["camera"].energies
    assert len(energies) == len(FPN)
    for x, e in zip(levels, energies):
        assert torch.allclose(e, (x ** 2).mean(dim=(1, 2, 3)))


def test_repair_exposes_deltas_after_forward(toy_host):
    host = toy_host()
    repaired = bfr.attach(host, camera("img_neck", FPN))
    with torch.no_grad():
        repaired(toy_batch(host))
    deltas = repaired.repairs["camera"].deltas
    assert [d.shape[1] for d in deltas] == FPN and all(torch.count_nonzero(d) == 0 for d in deltas)


def test_config_json_round_trip():
    cfg = bfr.RepairConfig(camera=bfr.CameraRepairConfig("img_neck", [256] * 5, bottleneck=64),
                           lidar=bfr.LidarRepairConfig("pts_backbone", 64, kind="dense"))
    again = bfr.RepairConfig.from_json(cfg.to_json())
    assert again == cfg and again.variant == "cl"
    with pytest.raises(ValueError):
        bfr.RepairConfig()


def test_save_load_reproduces_outputs_and_refuses_bad_checkpoints(tmp_path, toy_host):
    host = toy_host()
    batch = toy_batch(host)
    repaired = bfr.attach(host, camera("img_neck", FPN))
    perturb(repaired)
    with torch.no_grad():
        ref = repaired(batch)
    out_dir = repaired.save_repair(tmp_path / "rep")
    meta = json.loads((out_dir / "repair.json").read_text())
    assert meta["boundaries"] == {"camera": "img_neck"} and meta["variant"] == "c"
    n_repair = sum(p.numel() for p in repaired.repairs.parameters())
    assert (out_dir / "repair.safetensors").stat().st_size < 4 * n_repair + 4096  # the repair only

    same_host = toy_host()
    loaded = bfr.load_repair(same_host, out_dir)
    with torch.no_grad():
        again = loaded(batch)
    assert all(torch.equal(ref[k], again[k]) for k in ref)

    other = toy_host(seed=5)  # same architecture, other weights
    with pytest.raises(bfr.RepairCheckpointError, match="different weight values"):
        bfr.load_repair(other, out_dir)
    with pytest.warns(UserWarning, match="another host"):
        bfr.load_repair(toy_host(seed=5), out_dir, strict=False)
    wider = ToyFusionHost(width=8, fpn_channels=[16, 16, 16])
    with pytest.raises(bfr.RepairCheckpointError, match="other shapes"):
        bfr.load_repair(wider, out_dir)

    broken = tmp_path / "broken"
    broken.mkdir()
    (broken / "repair.json").write_text((out_dir / "repair.json").read_text())
    data = (out_dir / "repair.safetensors").read_bytes()
    (broken / "repair.safetensors").write_bytes(data[: len(data) // 2])
    with pytest.raises(bfr.RepairCheckpointError, match="truncated"):
        bfr.load_repair(toy_host(), broken)
    (broken / "repair.safetensors").unlink()
    with pytest.raises(bfr.RepairCheckpointError, match="repair.safetensors: missing"):
        bfr.load_repair(toy_host(), broken)
    with pytest.raises(bfr.RepairCheckpointError, match="repair.json: missing"):
        bfr.load_repair(toy_host(), tmp_path / "nowhere")

    bad_boundary = copy.deepcopy(meta)
    bad_boundary["config"]["camera"]["boundary"] = "img_head"
    (broken / "repair.json").write_text(json.dumps(bad_boundary))
    (broken / "repair.safetensors").write_bytes(data)
    with pytest.raises(SelectorError, match="no module 'img_head'"):
        bfr.load_repair(toy_host(), broken)


def test_camera_repair_recomputes_in_training_with_the_same_gradients():
    """Training-mode BFR-C recomputes eq. 3 in backward (activation checkpointing): same outputs and
    gradients as the plain forward, and only its inputs are saved for backward."""
    from bfr.repair.camera import CameraRepair

    torch.manual_seed(0)
    repair = CameraRepair([8, 4], bottleneck=8, groups=2)
    with torch.no_grad():
        for g in repair.gammas:
            g.normal_()
    levels = [torch.randn(2, 8, 6, 10), torch.randn(2, 4, 3, 5)]

    def run(training: bool) -> tuple[list[torch.Tensor], list[torch.Tensor], int]:
        repair.train(training)
        repair.zero_grad()
        saved = []
        with torch.autograd.graph.saved_tensors_hooks(lambda t: saved.append(t.shape) or t, lambda t: t):
            out = repair(levels)
        sum((o ** 2).sum() for o in out).backward()
        return out, [p.grad.clone() for p in repair.parameters()], saved

    out_plain, grads_plain, saved_plain = run(False)
    out_ckpt, grads_ckpt, saved_ckpt = run(True)
    for a, b in zip(out_plain, out_ckpt):
        torch.testing.assert_close(a, b, rtol=0, atol=0)
    for a, b in zip(grads_plain, grads_ckpt):
        torch.testing.assert_close(a, b)
    # plain: 3 convs, 2 GN, 2 ReLU and the gamma product per level; recomputed: only each level's inputs
    assert len(saved_plain) > 10
    assert saved_ckpt == [levels[0].shape, repair.gammas[0].shape, levels[1].shape, repair.gammas[1].shape]
    # eq. 3: the deltas are C' - C = gamma * R(C)
    torch.testing.assert_close(repair.deltas[1], repair.gammas[1].view(1, -1, 1, 1) * repair.residuals[1](levels[1]))


@pytest.mark.parametrize("field,kw", [
    ("boundary", dict(boundary="")),
    ("channels", dict(channels=[])),
    ("channels", dict(channels=[16, 0])),
    ("groups", dict(bottleneck=10, groups=4)),
    ("lr", dict(lr=-1.0)),
    ("residual_norm", dict(residual_norm="squared")),
])
def test_camera_config_checks_itself_when_written(field, kw):
    base = dict(boundary="img_neck", channels=[16, 16], bottleneck=16, groups=4)
    with pytest.raises(ValueError, match=f"CameraRepairConfig.{field}"):
        bfr.CameraRepairConfig(**{**base, **kw})


class Calibration:
    """An input object without ``__eq__`` (as OpenPCDet's and mmdet3d's calibration objects): two copies of
    it are never ``==``."""

    def __init__(self, p2: torch.Tensor, name: str) -> None:
        self.p2, self.name = p2, name


class CarriesInputs(ToyFusionHost):
    """A host that returns its input calibration objects beside its predictions (as OpenPCDet's do)."""

    def forward(self, batch):
        return {**super().forward(batch), "calib": batch["calib"]}


class Nondeterministic(ToyFusionHost):
    """A host whose output differs between two calls on the same input (as multi-threaded sparse
    convolutions on a CPU)."""

    def forward(self, batch):
        out = super().forward(batch)
        return {**out, "heatmap": out["heatmap"] + 1e-6 * torch.rand(())}


def fresh(cls):
    torch.manual_seed(0)
    return cls(width=8, fpn_channels=FPN).eval()


def test_identity_compares_objects_carried_from_the_input_field_by_field():
    host = fresh(CarriesInputs)
    batch = {**toy_batch(host), "calib": [Calibration(torch.eye(3, 4), "000008")]}
    report = bfr.attach(host, camera("img_neck", FPN)).verify_identity(batch)
    assert report.ok and report.tensors == 3  # heatmap, box and the calibration's P2
    # a field that differs is named
    rep = compare_outputs(
        [Calibration(torch.eye(3, 4), "a")], [Calibration(torch.eye(3, 4), "b")])
    assert rep.mismatches == ["output[0].name: str values differ"]


def test_a_host_that_differs_from_itself_is_named_not_blamed_on_the_repair():
    host = fresh(Nondeterministic)
    repaired = bfr.attach(host, camera("img_neck", FPN))
    with pytest.raises(bfr.NondeterministicHostError, match=r"the host itself .*torch\.set_num_threads\(1\)"):
        repaired.verify_identity(toy_batch(host))
    # a repair that is not an identity is still an IdentityError on a deterministic host
    host = fresh(ToyFusionHost)
    repaired = bfr.attach(host, camera("img_neck", FPN))
    perturb(repaired)  # the layer scales leave zero: no longer an identity
    with pytest.raises(bfr.IdentityError, match="values differ"):
        repaired.verify_identity(toy_batch(host))

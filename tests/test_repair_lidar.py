"""BFR-L: gate kernels, innovation routing, candidates, dense and sparse routes, losses.

Expected values are hand-computed from the paper's formulas (eqs. 6-7, §3.4), never taken from the
code under test.
"""
from __future__ import annotations

import dataclasses
import itertools
import math

import pytest
import torch
from torch import nn

from bfr.config import LidarRepairConfig, RepairConfig
from bfr.geometry import BevGrid, RangeImageSpec, spherical_projection
from bfr.repair import candidates
from bfr.repair.candidates import (
    RangeCandidate,
    bev_occupancy,
    scatter_max_bev,
    sparse_neighbours,
    stack_points,
)
from bfr.repair.gates import InnovationRouter, normalized_entropy, zero_scale_writeback
from bfr.repair.lidar import build_lidar_repair
from bfr.repair.losses import (
    lidar_candidate_teacher,
    lidar_clean_residual,
    lidar_layerscale,
    lidar_load_balance,
    lidar_losses,
)
from bfr.sparse import SparseTensor

GRID = {"range": [0.0, -8.0, 16.0, 8.0], "cell": [1.0, 1.0]}  # 16 x 16 cells


def dense_cfg(**kw) -> LidarRepairConfig:
    base = dict(boundary="bev", channels=8, grid=GRID, candidate_hidden=8,
                range_image={"beams": 8, "azimuth_bins": 32, "fov_deg": [-20.0, 10.0]})
    base.update(kw)
    return LidarRepairConfig(**base)


def sparse_cfg(**kw) -> LidarRepairConfig:
    base = dict(boundary="conv3", channels=8, kind="sparse", candidates=["neighbour", "mlp"])
    base.update(kw)
    return LidarRepairConfig(**base)


def cloud(n: int, seed: int = 0) -> torch.Tensor:
    """n points (x, y, z, intensity) inside GRID."""
    g = torch.Generator().manual_seed(seed)
    return torch.rand(n, 4, generator=g) * torch.tensor([16.0, 16.0, 3.0, 1.0]) - torch.tensor([0.0, 8.0, 1.5, 0.0])


def sparse_anchor(n: int = 60, channels: int = 8, seed: int = 0) -> SparseTensor:
    g = torch.Generator().manual_seed(seed)
    idx = torch.unique(torch.randint(0, 6, (n, 4), generator=g), dim=0)
    idx[:, 0] %= 2
    idx = torch.unique(idx, dim=0).int()
    return SparseTensor(torch.randn(len(idx), channels, generator=g), idx, (6, 6, 6), 2)


def bits(x: torch.Tensor) -> torch.Tensor:
    return x.contiguous().view(torch.int32)


def set_gamma(module, value: float) -> None:
    with torch.no_grad():
        module.router.gamma.fill_(value)


# --- gate kernels and the router ------------------------------------------------------------------


def identity_router(gate: str, beta: list[float], alpha: list[list[float]]) -> InnovationRouter:
    """C = d = 2, z_e = B_e (identity projections, zero bias), hand-set centres and logits."""
    r = InnovationRouter(2, len(beta) - 1, hidden=2, gate=gate)
    with torch.no_grad():
        r.proj_weight.copy_(torch.eye(2).expand(len(beta), 2, 2))
        r.proj_bias.zero_()
        r.alpha.copy_(torch.tensor(alpha))
        r.beta.copy_(torch.tensor(beta))
    return r


# anchor (0.3, 0.4) vs centre (0, 0): d0 = 0.5; candidate (1, 0) vs centre (1, 1): d1 = 1.
HAND_SCORES = {
    "polynomial": (2.0 - math.log(1.5), 0.5 - math.log(2.0)),
    "laplace": (2.0 - 0.5, 0.5 - 1.0),
    "gaussian": (2.0 - 0.25, 0.5 - 1.0),
    "constant": (2.0, 0.5),
}


@pytest.mark.parametrize("gate", sorted(HAND_SCORES))
def test_gate_kernel_matches_formula(gate):
    r = identity_router(gate, [2.0, 0.5], [[0.0, 0.0], [1.0, 1.0]])
    anchor = torch.tensor([[0.3, 0.4]])
    cand = torch.tensor([[[1.0, 0.0]]])
    a0, a1 = HAND_SCORES[gate]
    w1 = math.exp(a1) / (math.exp(a0) + math.exp(a1))
    with torch.no_grad():
        r.gamma.fill_(1.0)
        out, w, mix, rho = r(anchor, cand)
    assert w[:, 0].tolist() == pytest.approx([1 - w1, w1], rel=1e-6)
    # B' = B_0 + gamma * w_1 (B_1 - B_0) with (B_1 - B_0) = (0.7, -0.4)
    assert out[0].tolist() == pytest.approx([0.3 + 0.7 * w1, 0.4 - 0.4 * w1], rel=1e-6)
    h = -((1 - w1) * math.log(1 - w1) + w1 * math.log(w1)) / math.log(2)
    assert rho[0].tolist() == pytest.approx([h, 1 - w1], rel=1e-5)


def test_unknown_gate_names_the_field():
    with pytest.raises(ValueError, match="gate"):
        InnovationRouter(4, 1, gate="cauchy")
    with pytest.raises(ValueError, match="LidarRepairConfig.gate"):
        build_lidar_repair(sparse_cfg(gate="cauchy"))


def test_router_init_follows_paper():
    r = InnovationRouter(64, 2, hidden=16, anchor_logit=2.0)
    assert r.beta.tolist() == [2.0, 0.0, 0.0]
    assert torch.equal(r.gamma, torch.zeros(64))
    assert r.proj_weight.shape == (3, 16, 64)
    e2 = math.exp(2.0)
    assert r.prior.tolist() == pytest.approx([e2 / (e2 + 2), 1 / (e2 + 2), 1 / (e2 + 2)])


def test_writeback_equals_gamma_times_weighted_innovations():
    """B_e = B_0 + c_e and a constant gate: B' - B_0 = gamma * sum_e softmax(beta)_e c_e."""
    torch.manual_seed(0)
    r = InnovationRouter(4, 2, hidden=3, gate="constant", anchor_logit=2.0)
    gamma = torch.tensor([0.5, -1.0, 2.0, 0.25])
    with torch.no_grad():
        r.gamma.copy_(gamma)
    anchor = torch.randn(5, 4, 3, 3)
    c = torch.tensor([[1.0, 2.0, -1.0, 0.5], [-3.0, 0.0, 4.0, 1.0]])
    cands = anchor.unsqueeze(0) + c[:, None, :, None, None]
    e2 = math.exp(2.0)
    w1 = w2 = 1 / (e2 + 2)
    expected = gamma * (w1 * c[0] + w2 * c[1])
    with torch.no_grad():
        out, _, _, _ = r(anchor, cands)
    torch.testing.assert_close(out - anchor, expected[None, :, None, None].expand_as(anchor), rtol=1e-5, atol=1e-6)


def test_masked_candidate_gets_zero_weight():
    r = identity_router("polynomial", [2.0, 0.0, 0.0], [[0.0, 0.0]] * 3)
    anchor = torch.tensor([[1.0, 0.0]])
    cands = torch.tensor([[[2.0, 0.0]], [[7.0, 7.0]]])
    with torch.no_grad():
        _, w, _, rho = r(anchor, cands, valid=torch.tensor([[True], [False]]))
    a0, a1 = 2.0 - math.log(2.0), -math.log(3.0)
    w1 = math.exp(a1) / (math.exp(a0) + math.exp(a1))
    assert w[:, 0].tolist() == pytest.approx([1 - w1, w1, 0.0], rel=1e-6)
    h = -((1 - w1) * math.log(1 - w1) + w1 * math.log(w1)) / math.log(3)
    assert rho[0, 0].item() == pytest.approx(h, rel=1e-5)


def test_normalized_entropy_hand_values():
    w = torch.tensor([[1 / 3, 1.0, 0.5], [1 / 3, 0.0, 0.5], [1 / 3, 0.0, 0.0]])
    assert normalized_entropy(w, 0).tolist() == pytest.approx([1.0, 0.0, math.log(2) / math.log(3)], abs=1e-6)
    assert normalized_entropy(torch.ones(1, 4), 0).tolist() == [0.0] * 4


def test_zero_scale_writeback_is_bitwise_and_keeps_gamma_gradient():
    anchor = torch.tensor([[-0.0, 1.0, -2.5, 0.0]])
    mix = torch.tensor([[3.0, float("inf"), float("nan"), -1.0]])
    gamma = torch.zeros(1, 4, requires_grad=True)
    out = zero_scale_writeback(anchor, gamma, mix)
    assert torch.equal(bits(out), bits(anchor))  # -0.0 keeps its sign, inf / nan never leak in
    finite = torch.tensor([[3.0, 2.0, -1.0, -1.0]])
    g = torch.tensor([[1.0, 2.0, 3.0, 4.0]])
    gamma2 = torch.zeros(1, 4, requires_grad=True)
    mix2 = finite.clone().requires_grad_(True)
    zero_scale_writeback(anchor, gamma2, mix2).backward(g)
    assert gamma2.grad.tolist() == [[3.0, 4.0, -3.0, -4.0]]  # d/dgamma (B_0 + gamma mix) = mix
    assert mix2.grad.tolist() == [[0.0] * 4]
    with torch.no_grad():
        gamma2.fill_(2.0)
    assert zero_scale_writeback(anchor, gamma2, finite).tolist() == [[6.0, 5.0, -4.5, -2.0]]
    # channels whose gamma is still exactly zero stay bitwise (here -0.0 and 0.0 with nan / inf mixes)
    partly = torch.tensor([[0.0, 2.0, 0.0, 0.0]])
    out = zero_scale_writeback(anchor, partly, torch.tensor([[3.0, 2.0, float("nan"), float("inf")]]))
    assert torch.equal(bits(out[:, [0, 2, 3]]), bits(anchor[:, [0, 2, 3]])) and out[0, 1].item() == 5.0


# --- candidate geometry ---------------------------------------------------------------------------


def test_bev_grid_and_scatter_max():
    grid = BevGrid.from_dict(GRID)
    assert grid.shape == (16, 16) and grid.cell == (1.0, 1.0)
    xy = torch.tensor([[0.5, -7.5], [0.9, -7.1], [15.5, 7.5], [16.0, 0.0], [3.2, 1.7]])
    iy, ix, inside = grid.locate(xy)
    assert iy.tolist()[:3] + [iy[4].item()] == [0, 0, 15, 9] and ix.tolist()[:3] + [ix[4].item()] == [0, 0, 15, 3]
    assert inside.tolist() == [True, True, True, False, True]
    feats = torch.tensor([[1.0, -5.0], [2.0, -7.0], [3.0, 4.0], [9.0, 9.0], [-1.0, -2.0]])
    batch = torch.tensor([0, 0, 1, 1, 1])
    bev = scatter_max_bev(feats[inside], batch[inside], iy[inside], ix[inside], grid, 2)
    assert bev.shape == (2, 2, 16, 16)
    assert bev[0, :, 0, 0].tolist() == [2.0, -5.0]
    assert bev[1, :, 15, 15].tolist() == [3.0, 4.0]
    assert bev[1, :, 9, 3].tolist() == [-1.0, -2.0]  # negative maxima survive
    assert int((bev != 0).any(1).sum()) == 3  # every other cell is empty (0)
    occ = bev_occupancy(torch.cat([xy, torch.zeros(5, 2)], 1), batch, grid, 2)
    assert occ.sum().item() == 3 and occ[0, 0, 0, 0] and occ[1, 0, 9, 3]
    with pytest.raises(ValueError, match="grid"):
        BevGrid.from_dict({"range": [0, 0, 1, 1]})


def test_stack_points_pads_time_and_rejects_bad_shapes():
    pts, batch = stack_points([torch.ones(2, 4), torch.full((1, 6), 2.0)], torch.float32, torch.device("cpu"))
    assert pts.tolist() == [[1, 1, 1, 1, 0], [1, 1, 1, 1, 0], [2, 2, 2, 2, 2]]
    assert batch.tolist() == [0, 0, 1]
    with pytest.raises(ValueError, match=r"points\[1\]"):
        stack_points([torch.ones(2, 4), torch.ones(3, 3)], torch.float32, torch.device("cpu"))


def test_spherical_projection_hand_cases():
    spec = RangeImageSpec(beams=32, azimuth_bins=64, fov_deg=(-30.0, 10.0))
    def at(azimuth_deg, elevation_deg, dist=10.0):
        a, e = math.radians(azimuth_deg), math.radians(elevation_deg)
        return [dist * math.cos(e) * math.cos(a), dist * math.cos(e) * math.sin(a), dist * math.sin(e)]

    pts = torch.tensor([at(10, -2), at(100, -2), at(-80, -2), at(10, -26), at(10, 40)])
    row, col, r = spherical_projection(pts, spec)
    # u = 0.5 (1 - phi / 180) * 64: 30.2, 14.2, 46.2; v = (1 - (theta + 30) / 40) * 32: 9.6, 28.8; above fov -> 0
    assert col.tolist() == [30, 14, 46, 30, 30]
    assert row.tolist() == [9, 9, 9, 28, 0]
    assert r[0].item() == pytest.approx(10.0)


def test_range_image_keeps_nearest_point_per_pixel():
    spec = RangeImageSpec(beams=4, azimuth_bins=8, fov_deg=(-10.0, 10.0))
    route = RangeCandidate(4, 4, BevGrid.from_dict(GRID), spec)
    pts = torch.tensor([[8.0, 0.0, 0.0, 0.1, 0.0], [4.0, 0.0, 0.0, 0.7, 0.0], [0.0, 5.0, 0.0, 0.3, 0.0]])
    image, pixel = route.range_image(pts, torch.tensor([0, 0, 1]), 2)
    assert image.shape == (2, 7, 4, 8)
    assert pixel[0] == pixel[1]
    b, rest = divmod(int(pixel[0]), 32)
    v, u = divmod(rest, 8)
    assert image[b, :, v, u].tolist() == pytest.approx([4.0, 4.0, 0.0, 0.0, 0.7, 0.0, 1.0])
    assert int(image[:, 6].sum()) == 2  # two occupied pixels


def brute_force_neighbours(indices: torch.Tensor, shape) -> list[list[int]]:
    where = {tuple(r): i for i, r in enumerate(indices.tolist())}
    out = []
    for off in itertools.product((-1, 0, 1), repeat=indices.shape[1] - 1):
        row = []
        for r in indices.tolist():
            c = [r[1 + d] + off[d] for d in range(len(off))]
            ok = all(0 <= c[d] < shape[d] for d in range(len(off)))
            row.append(where.get((r[0], *c), -1) if ok else -1)
        out.append(row)
    return out


@pytest.mark.parametrize("lookup", ["direct table", "sorted keys"])
@pytest.mark.parametrize("dims", [2, 3])
def test_sparse_neighbours_match_brute_force(dims, lookup, monkeypatch):
    if lookup == "sorted keys":
        monkeypatch.setattr(candidates, "DIRECT_TABLE_CELLS", 0)
    g = torch.Generator().manual_seed(dims)
    shape = (4, 5, 3)[:dims]
    idx = torch.unique(torch.cat([torch.randint(0, 2, (40, 1), generator=g),
                                  torch.randint(0, 3, (40, dims), generator=g)], 1), dim=0)
    idx = idx[torch.randperm(len(idx), generator=g)].int()
    got = sparse_neighbours(idx, shape)
    assert got.tolist() == brute_force_neighbours(idx, shape)
    centre = 3 ** dims // 2
    assert got[centre].tolist() == list(range(len(idx)))


@pytest.mark.parametrize("table_cells", [0, 1 << 24])
def test_sparse_neighbours_do_not_wrap_across_rows_or_samples(table_cells, monkeypatch):
    monkeypatch.setattr(candidates, "DIRECT_TABLE_CELLS", table_cells)
    # (0, y=0, x=3) and (0, y=1, x=0) are adjacent in row-major order but not on the grid;
    # (0, 1, 3) and (1, 0, 0) are adjacent in memory but belong to different samples.
    idx = torch.tensor([[0, 0, 3], [0, 1, 0], [0, 1, 3], [1, 0, 0]], dtype=torch.int32)
    got = sparse_neighbours(idx, (2, 4))
    assert got.tolist() == brute_force_neighbours(idx, (2, 4))
    assert not (got[:, 0] == 1).any() and not (got[:, 2] == 3).any()
    with pytest.raises(ValueError, match="outside the spatial shape"):
        sparse_neighbours(torch.tensor([[0, 2, 0]]), (2, 4))


def test_neighbour_aggregation_matches_brute_force_sum():
    """agg_u = b + sum_k w_k * x_{u+k} over the active neighbours (inactive ones count as zero)."""
    g = torch.Generator().manual_seed(3)
    idx = torch.unique(torch.randint(0, 4, (30, 3), generator=g), dim=0)
    idx[:, 0] %= 2
    idx = torch.unique(idx, dim=0).int()
    x = torch.randn(len(idx), 3, generator=g)
    cand = candidates.NeighbourCandidate(3, 4, dims=2)
    with torch.no_grad():
        cand.bias.copy_(torch.tensor([0.5, -1.0, 2.0]))
    table = brute_force_neighbours(idx, (4, 4))
    w = cand.weight.detach().tolist()
    expected = []
    for u in range(len(idx)):
        acc = [0.5, -1.0, 2.0]
        for k, row in enumerate(table):
            if row[u] >= 0:
                acc = [a + w[k][ch] * float(x[row[u], ch]) for ch, a in enumerate(acc)]
        expected.append(acc)
    got = cand.aggregate(x, sparse_neighbours(idx, (4, 4)))
    torch.testing.assert_close(got, torch.tensor(expected), rtol=1e-5, atol=1e-6)


# --- the module: identity, write-back, support, gradients, degenerate inputs ----------------------


DENSE_SETS = [["adapter", "point", "range"], ["adapter"], ["point", "range"]]


@pytest.mark.parametrize("candidates", DENSE_SETS)
@pytest.mark.parametrize("gate", ["polynomial", "laplace", "gaussian", "constant"])
def test_dense_identity_at_init(candidates, gate):
    torch.manual_seed(0)
    m = build_lidar_repair(dense_cfg(candidates=candidates, gate=gate)).train()
    anchor = torch.relu(torch.randn(2, 8, 16, 16))
    anchor[0, 0, :2] = -0.0  # signed zeros must survive bit for bit
    out = m(anchor, [cloud(300), cloud(5, seed=1)])
    assert torch.equal(bits(out), bits(anchor))
    assert m.rho.shape == (2, 2, 16, 16)
    ent = m.rho[:, 0]
    assert bool(((ent >= 0) & (ent <= 1)).all())


def test_sparse_identity_at_init_keeps_support():
    torch.manual_seed(0)
    m = build_lidar_repair(sparse_cfg())
    st = sparse_anchor()
    st.features[0, :3] = -0.0
    for mode in (True, False):
        m.train(mode)
        out = m(st)
        assert isinstance(out, SparseTensor)
        assert out.indices is st.indices and out.spatial_shape == st.spatial_shape and out.batch_size == 2
        assert torch.equal(bits(out.features), bits(st.features))
        assert m.rho.shape == (len(st.features), 2)


class ShiftCandidate(nn.Module):
    """A stand-in builder returning B_0 + c (c per channel), whatever the route's signature."""

    needs_points = False

    def __init__(self, c: torch.Tensor) -> None:
        super().__init__()
        self.c = c

    def forward(self, x, *_):
        return x + self.c.view(1, -1, *(1,) * (x.dim() - 2))


@pytest.mark.parametrize("kind", ["dense", "sparse"])
def test_module_writeback_with_shifted_candidates(kind):
    """gamma != 0, B_e = B_0 + c_e, constant gate: B' - B_0 = gamma * sum_e softmax(beta)_e c_e."""
    torch.manual_seed(0)
    cfg = (dense_cfg(candidates=["adapter", "point"], gate="constant") if kind == "dense"
           else sparse_cfg(gate="constant"))
    m = build_lidar_repair(cfg)
    c = [torch.linspace(-1, 1, 8), torch.arange(8.0)]
    for name, shift in zip(list(m.candidates), c):
        m.candidates[name] = ShiftCandidate(shift)
    gamma = torch.linspace(0.5, 2.0, 8)
    with torch.no_grad():
        m.router.gamma.copy_(gamma)
    w = 1 / (math.exp(2.0) + 2)
    expected = gamma * w * (c[0] + c[1])
    if kind == "dense":
        anchor = torch.randn(2, 8, 16, 16)
        out = m(anchor, [cloud(10), cloud(10, 1)])
        torch.testing.assert_close(out - anchor, expected.view(1, 8, 1, 1).expand_as(anchor), rtol=1e-5, atol=1e-6)
    else:
        st = sparse_anchor()
        out = m(st)
        assert out.indices is st.indices and torch.equal(out.indices, st.indices.clone())
        torch.testing.assert_close(out.features - st.features, expected.expand_as(st.features), rtol=1e-5, atol=1e-6)


def test_sparse_indices_unchanged_after_nonzero_repair():
    torch.manual_seed(0)
    m = build_lidar_repair(sparse_cfg())
    set_gamma(m, 0.3)
    st = sparse_anchor()
    before = st.indices.clone()
    out = m(st)
    assert out.indices is st.indices and torch.equal(out.indices, before)
    assert not torch.equal(out.features, st.features)


class DuckSparse:
    """spconv-like container without spatial_shape / batch_size (only the duck-typed trio)."""

    def __init__(self, features, indices):
        self.features, self.indices = features, indices

    def replace_feature(self, f):
        return DuckSparse(f, self.indices)


def test_duck_typed_sparse_container():
    st = sparse_anchor()
    m = build_lidar_repair(sparse_cfg()).train()
    set_gamma(m, 0.1)
    out = m(DuckSparse(st.features, st.indices))
    assert isinstance(out, DuckSparse) and out.indices is st.indices
    assert m.aux["batch_size"] == 2


def assert_grads(m, names):
    grads = {n: p.grad for n, p in m.named_parameters()}
    for n in names:
        assert grads[n] is not None and torch.isfinite(grads[n]).all() and grads[n].abs().sum() > 0, n


@pytest.mark.parametrize("kind", ["dense", "sparse"])
def test_gradients_reach_alpha_beta_gamma_and_candidates(kind):
    torch.manual_seed(0)
    if kind == "dense":
        m = build_lidar_repair(dense_cfg()).train()
        anchor = torch.relu(torch.randn(2, 8, 16, 16))
        run = lambda: m(anchor, [cloud(400), cloud(200, 1)])  # noqa: E731
    else:
        m = build_lidar_repair(sparse_cfg()).train()
        st = sparse_anchor()
        run = lambda: m(st).features  # noqa: E731
    # At init only gamma can move the output (the rest is scaled by gamma = 0) ...
    target = torch.randn_like(run())
    ((run() - target) ** 2).sum().backward()
    assert m.router.gamma.grad.abs().sum() > 0
    assert m.router.alpha.grad is None or m.router.alpha.grad.abs().sum() == 0
    # ... once gamma is non-zero, the detection-side gradient reaches everything.
    m.zero_grad()
    set_gamma(m, 0.5)
    ((run() - target) ** 2).sum().backward()
    assert_grads(m, [n for n, _ in m.named_parameters()])


def test_dense_empty_and_tiny_clouds_never_crash():
    torch.manual_seed(0)
    m = build_lidar_repair(dense_cfg(candidates=["point", "range"])).train()
    set_gamma(m, 1.0)
    anchor = torch.randn(3, 8, 16, 16)
    outside = torch.tensor([[100.0, 100.0, 0.0, 1.0]])  # out of the BEV grid
    origin = torch.zeros(1, 4)
    out = m(anchor, [torch.zeros(0, 4), outside, origin[:, :4]])
    occupied = m.aux["occupancy"]
    # sample 2's origin point occupies one cell; nothing else has point evidence
    assert occupied[:2].sum() == 0 and occupied[2].sum() == 1
    free = ~occupied.expand_as(anchor)
    assert torch.equal(out[free], anchor[free])  # no evidence: output = anchor
    assert torch.equal(m.aux["candidates"][:, :2], torch.zeros_like(m.aux["candidates"][:, :2]))
    assert torch.isfinite(out).all()
    out = m(anchor[:1], [torch.zeros(0, 4)])
    assert torch.equal(out, anchor[:1]) and torch.equal(m.rho[:, 1], torch.ones(1, 16, 16))
    one = m(anchor[:1], [cloud(1)])
    assert torch.isfinite(one).all()
    losses = lidar_losses(m, m.cfg, torch.tensor([True]))
    assert all(torch.isfinite(v) for v in losses.values())


def test_sparse_empty_and_single_site():
    m = build_lidar_repair(sparse_cfg()).train()
    set_gamma(m, 1.0)
    empty = SparseTensor(torch.zeros(0, 8), torch.zeros(0, 4, dtype=torch.int32), (6, 6, 6), 1)
    out = m(empty)
    assert out.features.shape == (0, 8) and out.indices is empty.indices
    assert m.rho.shape == (0, 2)
    losses = lidar_losses(m, m.cfg, torch.tensor([True]))
    assert set(losses) == {"lidar_balance", "lidar_layerscale", "lidar_residual"}
    one = SparseTensor(torch.randn(1, 8), torch.tensor([[0, 5, 5, 5]], dtype=torch.int32), (6, 6, 6), 1)
    assert torch.isfinite(m(one).features).all()


def test_points_required_and_shapes_checked():
    m = build_lidar_repair(dense_cfg())
    with pytest.raises(ValueError, match="points=None"):
        m(torch.zeros(1, 8, 16, 16))
    with pytest.raises(ValueError, match="2 point clouds for a batch of 1"):
        m(torch.zeros(1, 8, 16, 16), [cloud(3), cloud(3)])
    with pytest.raises(ValueError, match=r"\(B, 8, H, W\)"):
        m(torch.zeros(1, 4, 16, 16), [cloud(3)])
    with pytest.raises(TypeError, match="kind='dense' got a sparse"):
        m(sparse_anchor())
    with pytest.raises(TypeError, match="kind='sparse' got a dense"):
        build_lidar_repair(sparse_cfg())(torch.zeros(1, 8, 4, 4))
    adapter_only = build_lidar_repair(dense_cfg(candidates=["adapter"], grid=None))
    assert torch.equal(adapter_only(torch.ones(1, 8, 4, 4)), torch.ones(1, 8, 4, 4))


@pytest.mark.parametrize("field,kw", [
    ("kind", dict(kind="voxel")),
    ("candidates", dict(candidates=["adapter", "neighbour"])),
    ("candidates", dict(candidates=["adapter", "adapter"])),
    ("grid", dict(grid=None)),
    ("range_image", dict(range_image={"beams": 0})),
    ("range_image", dict(range_image={"rows": 4})),
    ("channels", dict(channels=0)),
])
def test_config_errors_name_the_field(field, kw):
    with pytest.raises(ValueError, match=f"LidarRepairConfig.{field}"):
        build_lidar_repair(dense_cfg(**kw))


def test_config_json_round_trip():
    cfg = RepairConfig(lidar=[dense_cfg(), sparse_cfg(sparse_dims=2)])
    back = RepairConfig.from_json(cfg.to_json())
    assert [dataclasses.asdict(c) for c in back.lidar] == [dataclasses.asdict(c) for c in cfg.lidar]


def test_parameter_count_of_focals_instances():
    """Two 64-channel sparse instances (x_conv3, x_conv4), d = 16, candidates of width 64."""
    m = build_lidar_repair(sparse_cfg(channels=64))
    per = sum(p.numel() for p in m.parameters())
    # neighbour: 27*64 + 64 + 2*(64*64 + 64); mlp: 2*(64*64 + 64) - 64 + 64; router: 3*(16*64 + 16) + 3*16 + 3 + 64
    neighbour = 27 * 64 + 64 + (64 * 64 + 64) * 2
    mlp = (64 * 64 + 64) * 2
    router = 3 * (16 * 64 + 16) + 3 * 16 + 3 + 64
    assert per == neighbour + mlp + router
    assert 0.03e6 < 2 * per < 0.09e6  # paper Table 5: the two instances add about 0.06 M


# --- losses -------------------------------------------------------------------------------------


def test_candidate_teacher_hand_values():
    anchor = torch.zeros(1, 2, 1, 2)
    anchor[0, :, 0, 0] = torch.tensor([1.0, 0.0])
    anchor[0, :, 0, 1] = torch.tensor([5.0, 5.0])
    occ = torch.tensor([[[[True, False]]]])
    same = anchor.unsqueeze(0).clone()
    assert lidar_candidate_teacher(same, anchor, occ).item() == pytest.approx(0.0, abs=1e-7)
    # candidate (0, 3) at the occupied cell: SmoothL1 per channel (0.5, 2.5) -> mean 1.5; cos = 0
    cand = same.clone()
    cand[0, 0, :, 0, 0] = torch.tensor([0.0, 3.0])
    assert lidar_candidate_teacher(cand, anchor, occ).item() == pytest.approx(0.5 * (1.5 + 0.5), rel=1e-6)
    # two candidates sum; no occupied cell gives 0
    both = torch.cat([cand, cand])
    assert lidar_candidate_teacher(both, anchor, occ).item() == pytest.approx(2.0, rel=1e-6)
    assert lidar_candidate_teacher(both, anchor, torch.zeros_like(occ)).item() == 0.0
    # the anchor is a detached target
    a = anchor.clone().requires_grad_(True)
    c = cand.clone().requires_grad_(True)
    lidar_candidate_teacher(c, a, occ).backward()
    assert a.grad is None and c.grad.abs().sum() > 0


def test_load_balance_hand_values():
    prior = torch.tensor([0.5, 0.25, 0.25])
    at_prior = prior.view(3, 1, 1).expand(3, 2, 2)
    assert lidar_load_balance(at_prior, prior).item() == pytest.approx(0.0, abs=1e-7)
    # p = (0.5, 0.5, 0): q = (1, 0): 2 * 1 - 1 = 1; KL = 0.5 log(0.5 / 0.5) + 0.5 log(0.5 / 0.25) = 0.5 log 2
    skew = torch.tensor([0.5, 0.5, 0.0]).view(3, 1).expand(3, 4)
    assert lidar_load_balance(skew, prior).item() == pytest.approx(1.0 + 0.05 * 0.5 * math.log(2), rel=1e-6)
    two = torch.tensor([[0.6], [0.4]])
    kl = 0.6 * math.log(0.6 / 0.8) + 0.4 * math.log(0.4 / 0.2)
    assert lidar_load_balance(two, torch.tensor([0.8, 0.2])).item() == pytest.approx(0.05 * kl, rel=1e-5)


def test_layerscale_and_clean_residual_hand_values():
    gamma = torch.tensor([1.0, 2.0])
    assert lidar_layerscale(gamma).item() == pytest.approx(2.5)
    mix = torch.ones(2, 2, 1, 1)  # delta = gamma * mix = (1, 2) in both samples -> mean(delta^2) = 2.5
    assert lidar_clean_residual(mix, gamma, torch.tensor([True, False])).item() == pytest.approx(2.5 / 2)
    assert lidar_clean_residual(mix, gamma, torch.tensor([False, False])).item() == 0.0
    # sparse: sample 0 has sites with delta (1, 2) and (0, 0); sample 1 one site with (2, 4)
    smix = torch.tensor([[1.0, 1.0], [0.0, 0.0], [2.0, 2.0]])
    batch = torch.tensor([0, 0, 1])
    got = lidar_clean_residual(smix, gamma, torch.tensor([True, True]), batch)
    assert got.item() == pytest.approx(((2.5 + 0.0) / 2 + (4 + 16) / 2) / 2)


def test_lidar_losses_training_only_and_weighted():
    torch.manual_seed(0)
    cfg = dense_cfg()
    m = build_lidar_repair(cfg).train()
    anchor = torch.relu(torch.randn(2, 8, 16, 16))
    m(anchor, [cloud(200), cloud(50, 1)])
    got = lidar_losses(m, cfg, torch.tensor([True, False]))
    assert set(got) == {"lidar_teacher", "lidar_balance", "lidar_layerscale", "lidar_residual"}
    assert all(v.dim() == 0 and torch.isfinite(v) for v in got.values())
    raw = lidar_load_balance(m.aux["weights"], m.router.prior)
    assert got["lidar_balance"].item() == pytest.approx(0.01 * raw.item())
    got["lidar_teacher"].backward()
    assert all(p.grad is not None for p in m.candidates["point"].parameters())
    sparse = sparse_cfg()
    s = build_lidar_repair(sparse).train()
    s(sparse_anchor())
    assert "lidar_teacher" not in lidar_losses(s, sparse, torch.tensor([True, True]))
    m.eval()
    m(anchor, [cloud(200), cloud(50, 1)])
    assert m.aux == {} and lidar_losses(m, cfg, torch.tensor([True, False])) == {}
    assert m.rho is not None


def test_teacher_sites_without_points_are_the_active_anchor_cells():
    m = build_lidar_repair(dense_cfg(candidates=["adapter"], grid=None)).train()
    anchor = torch.zeros(1, 8, 4, 4)
    anchor[0, 3, 1, 2] = 1.0
    anchor[0, 0, 3, 0] = -2.0
    m(anchor)
    occ = m.aux["occupancy"][0, 0]
    assert occ.nonzero().tolist() == [[1, 2], [3, 0]]
    assert "lidar_teacher" in lidar_losses(m, m.cfg, torch.tensor([True]))


def test_default_candidates_follow_kind():
    assert LidarRepairConfig("conv3", 32, kind="sparse").candidates == ["neighbour", "mlp"]
    assert LidarRepairConfig("bev", 32).candidates == ["adapter", "point", "range"]
    build_lidar_repair(LidarRepairConfig("conv3", 32, kind="sparse"))  # builds without naming candidates


@pytest.mark.parametrize("field,kw", [
    ("kind", dict(kind="voxel")),
    ("candidates", dict(candidates=["mlp"])),
    ("gate", dict(gate="sigmoid")),
    ("hidden", dict(hidden=0)),
    ("grid", dict(grid={"range": [0, 0, 1]})),
    ("range_image", dict(range_image={"fov_deg": [10.0, -10.0]})),
    ("lr", dict(lr=0.0)),
])
def test_lidar_config_checks_itself_when_written(field, kw):
    with pytest.raises(ValueError, match=f"LidarRepairConfig.{field}"):
        dense_cfg(**kw)
    with pytest.raises(ValueError, match=f"LidarRepairConfig.{field}"):
        dataclasses.replace(dense_cfg(), **kw)


def test_typed_fields_and_router_gates():
    from bfr.config import GATES
    from bfr.repair.gates import GATE_KERNELS

    cfg = dense_cfg()
    assert isinstance(cfg.grid, BevGrid) and cfg.grid.shape == (16, 16)
    assert isinstance(cfg.range_image, RangeImageSpec) and cfg.range_image.beams == 8
    assert set(GATES) == set(GATE_KERNELS)
    with pytest.raises(ValueError, match=r"RepairConfig.lidar\[0\].*unknown field"):
        RepairConfig.from_dict({"lidar": [{"boundary": "bev", "channels": 8, "cell": 1.0}]})

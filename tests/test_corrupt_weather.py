"""Weather corruptions: Mie series, Hahner fog integral, LISA rain/snow, and the four registry entries.

References used here (never the code under test): the published tables in
``tests/data/testvectors/weather`` (PyMieScatt water efficiencies, Hahner's fog lookup tables),
Bohren & Huffman's worked example, the Rayleigh limit, a direct per-point transcription of LISA's
Monte Carlo (Kilic et al.; 3D_Corruptions_AD ``utils/lisa.py``), and hand-computed values.
"""
from __future__ import annotations


import numpy as np
import pytest

import bfr.corrupt as corrupt
from bfr.corrupt import frames, weather
from bfr.corrupt.entries import weather as weather_entries
from bfr.corrupt.fog_model import backscatter_ratio, simulate_fog, soft_target_table
from bfr.corrupt.lisa import (LOST, MARSHALL_GUNN, MARSHALL_PALMER, OBJECT, SCATTERED, LidarParams,
                              extinction_backscatter, fresnel, lisa)
from bfr.corrupt.mie import mie_efficiencies, mie_table
from bfr.data import Frame
from bfr.data.kitti import KittiDataset, read_calib
from bfr.data.nuscenes import read_sample_info
from _world import KITTI_FIXTURES, NUSCENES_FIXTURES, TESTVECTORS

VECTORS = TESTVECTORS / "weather"
WEATHER = ("snow", "rain", "fog", "strong_sunlight")
FOG_ALPHAS = ("0.005", "0.01", "0.02", "0.03", "0.06")


# ----- fixtures -----------------------------------------------------------------------------------


@pytest.fixture(scope="module")
def kitti_frame() -> Frame:
    ds = KittiDataset(KITTI_FIXTURES, split="val")
    frames = [ds[i] for i in range(len(ds))]
    return next(f for f in frames if f.frame_id == "000008")


def _cloud(rng: np.random.Generator, n: int, r_lo: float, r_hi: float, refl_hi: float = 1.0) -> np.ndarray:
    """(n, 4) float32 points in front of a KITTI car: x forward, 2 deg up to 24 deg down."""
    r = rng.uniform(r_lo, r_hi, n)
    az = np.radians(rng.uniform(-40, 40, n))
    el = np.radians(rng.uniform(-24, 2, n))
    xyz = np.stack([r * np.cos(el) * np.cos(az), r * np.cos(el) * np.sin(az), r * np.sin(el)], 1)
    return np.concatenate([xyz, rng.uniform(0, refl_hi, (n, 1))], 1).astype(np.float32)


@pytest.fixture(scope="module")
def synthetic_frame() -> Frame:
    """3,000 random points, a small smooth image, the fixture's real KITTI calibration."""
    rng = np.random.default_rng(7)
    calib = read_calib(KITTI_FIXTURES / "training" / "calib" / "000008.txt")
    v, u = np.mgrid[0:120, 0:400]
    image = np.stack([(u * 0.5) % 256, (v * 2.0) % 256, np.full_like(u, 90)], -1).astype(np.uint8)
    return Frame("synthetic", _cloud(rng, 3000, 2, 70), images={"image_2": image}, calib=calib,
                 boxes=None, labels=None, meta={"dataset": "kitti", "forward_axis": "x"})


@pytest.fixture(scope="module")
def wall_frame(synthetic_frame: Frame) -> Frame:
    """A dense wall of points 15 m ahead covering the whole image (for the sun disc)."""
    yy, zz = np.meshgrid(np.linspace(-12, 12, 241), np.linspace(-4, 6, 101))
    pts = np.stack([np.full(yy.size, 15.0), yy.ravel(), zz.ravel(), np.full(yy.size, 0.5)], 1)
    image = np.full((375, 1242, 3), 60, dtype=np.uint8)
    return synthetic_frame.replace(frame_id="wall", points=pts.astype(np.float32), images={"image_2": image})


# ----- Mie ------------------------------------------------------------------------------------------


def test_mie_bohren_huffman_example_and_rayleigh_limit():
    # Bohren & Huffman (1983) Appendix A worked example: n = 1.55, r = 0.525 um, lambda = 0.6328 um
    x = np.array([2 * np.pi * 0.525 / 0.6328])
    q_ext, q_sca, q_back = mie_efficiencies(1.55, x)
    assert q_ext[0] == pytest.approx(3.10543, abs=1e-5)
    assert q_sca[0] == pytest.approx(3.10543, abs=1e-5)
    assert q_back[0] == pytest.approx(2.92534, abs=1e-5)
    # Rayleigh: Q_sca = 8/3 x^4 |K|^2, Q_back = 4 x^4 |K|^2, K = (m^2 - 1) / (m^2 + 2)
    m, x = 1.5, np.array([1e-3])
    k2 = ((m * m - 1) / (m * m + 2)) ** 2
    q_ext, q_sca, q_back = mie_efficiencies(m, x)
    assert q_sca[0] == pytest.approx(8 / 3 * 1e-12 * k2, rel=1e-5)
    assert q_back[0] == pytest.approx(4 * 1e-12 * k2, rel=1e-5)
    # an absorbing sphere extinguishes more than it scatters; a real index conserves energy
    q_ext, q_sca, _ = mie_efficiencies(1.5 + 0.1j, np.array([1.0, 10.0]))
    assert np.all(q_ext > q_sca)
    q_ext, q_sca, _ = mie_efficiencies(1.328, np.array([0.5, 5.0, 500.0]))
    np.testing.assert_allclose(q_ext, q_sca, rtol=1e-10)


def test_mie_vectorization_is_per_particle():
    x = np.array([300.0, 0.2, 15.0, 3.0, 0.01])
    together = np.stack(mie_efficiencies(1.328, x))
    alone = np.stack([np.concatenate(mie_efficiencies(1.328, x[i : i + 1])) for i in range(len(x))], 1)
    np.testing.assert_allclose(together, alone, rtol=1e-13)
    with pytest.raises(ValueError, match="> 0"):
        mie_efficiencies(1.328, np.array([1.0, -2.0]))


def test_mie_matches_published_water_table():
    ref = np.load(VECTORS / "mie_water_n1.328_905nm.npz")
    d, q_ext, q_back = mie_table(1.328)
    np.testing.assert_allclose(d, ref["D"], rtol=1e-12)
    x = np.pi * d * 1e6 / 905.0
    exact = (x > 0.05) & (x < 30)  # where the published series is itself converged
    np.testing.assert_allclose(q_ext[exact], ref["qext"][exact], rtol=1e-7)
    np.testing.assert_allclose(q_back[exact], ref["qback"][exact], rtol=1e-7)
    # x <= 0.05: the table holds PyMieScatt's Rayleigh approximation (error O(x^2))
    small = x <= 0.05
    np.testing.assert_allclose(q_ext[small], ref["qext"][small], rtol=2e-3)
    np.testing.assert_allclose(q_back[small], ref["qback"][small], rtol=2e-3)
    # x >= 30: the table's D_n recurrence starts too close to |mx| (see mie.py); Q_ext still agrees
    # closely and tends to 2 (extinction paradox) as 2 + ~2 x^(-2/3) (van de Hulst 1957, §12.32)
    large = x >= 30
    np.testing.assert_allclose(q_ext[large], ref["qext"][large], rtol=3e-3)
    far = x > 1e4
    assert np.all(np.abs(q_ext[far] - 2.0) < 3 * x[far] ** (-2 / 3))
    # what LISA uses: the extinction coefficient of each KITTI-C rain rate
    for rate in weather_entries.RATES:
        n_d = MARSHALL_PALMER.size_distribution(d, rate)
        alpha_ref = 1e-6 * np.pi / 4 * np.trapezoid(d**2 * ref["qext"] * n_d, d)
        assert extinction_backscatter(MARSHALL_PALMER, rate)[0] == pytest.approx(alpha_ref, rel=1e-3)


def test_extinction_coefficient_geometric_limit():
    # Q_ext ~ 2 for drops >> 905 nm: alpha ~ 1e-6 pi/4 * 2 * N0 * 2 / Lambda^3 = 1e-6 pi N0 / Lambda^3
    for model in (MARSHALL_PALMER, MARSHALL_GUNN):
        for rate in (0.2, 7.29):
            approx = 1e-6 * np.pi * model.n0(rate) / model.lam(rate) ** 3
            assert extinction_backscatter(model, rate)[0] == pytest.approx(approx, rel=0.02)


# ----- fog ------------------------------------------------------------------------------------------


@pytest.mark.parametrize("alpha", FOG_ALPHAS)
def test_fog_integral_matches_published_tables(alpha):
    ref = np.load(VECTORS / f"fog_integral_alpha_{alpha}.npz")
    r0, fog_distance, fog_integral = soft_target_table(float(alpha))
    np.testing.assert_allclose(r0, ref["r0"], atol=1e-12)
    np.testing.assert_allclose(fog_distance, ref["fog_distance"], atol=1e-9)
    np.testing.assert_allclose(fog_integral, ref["fog_integral"], rtol=1e-9, atol=1e-30)


def test_fog_point_rule_by_hand():
    """Each point against the published table: hard = round(e^{-2 a r} i), fog = I r^2 i beta/beta0."""
    alpha = 0.06
    ref = np.load(VECTORS / "fog_integral_alpha_0.06.npz")
    pts = np.array([[3.0, 0, 0, 0.9], [10.0, 0, 0, 1.0], [40.0, 0, 0, 0.5], [0.5, 0, 0, 0.3]], np.float32)
    out, fog_mask = simulate_fog(pts, alpha, np.random.default_rng(0), noise=0.0)
    ratio = (0.046 * alpha / np.log(20)) / (1e-6 / np.pi)
    assert backscatter_ratio(alpha) == pytest.approx(ratio)
    for p, o, is_fog in zip(pts, out, fog_mask):
        r, i = float(np.linalg.norm(p[:3])), float(p[3]) * 255
        k = int(round(r * 10))
        hard = np.round(np.exp(-2 * alpha * r) * i)
        fog = min(ref["fog_integral"][k] * i * r * r * ratio, 255.0)
        assert is_fog == (fog > hard)
        assert o[3] == pytest.approx((fog if fog > hard else hard) / 255, rel=1e-6)
        assert np.linalg.norm(o[:3]) == pytest.approx(ref["fog_distance"][k] if fog > hard else r, rel=1e-6)
    assert fog_mask.tolist() == [False, False, True, False]
    # an explicit beta replaces 0.046 / MOR (the reference's constant beta, MultiCorrupt's pairs)
    assert backscatter_ratio(0.005, beta=0.046 * 0.06 / np.log(20)) == pytest.approx(backscatter_ratio(0.06))
    out_beta, _ = simulate_fog(pts, alpha, np.random.default_rng(0), noise=0.0, beta=0.046 * alpha / np.log(20))
    assert out_beta.tobytes() == out.tobytes()


def test_fog_returns_move_closer_and_dim_as_alpha_grows(synthetic_frame, kitti_frame):
    for pts in (synthetic_frame.points, kitti_frame.points):
        ranges, means, fog_fracs = [], [], []
        for alpha in weather_entries.FOG_ALPHA:
            out, mask = simulate_fog(pts, alpha, np.random.default_rng(1))
            assert out.shape == pts.shape and out.dtype == np.float32
            ranges.append(np.linalg.norm(out[:, :3], axis=1).mean())
            means.append(out[:, 3].mean())
            fog_fracs.append(mask.mean())
            r_in, r_out = np.linalg.norm(pts[mask, :3], axis=1), np.linalg.norm(out[mask, :3], axis=1)
            assert np.all(r_out < r_in)  # a fog echo comes from in front of the target
            assert np.all((out[:, 3] >= 0) & (out[:, 3] <= 1))
        assert np.all(np.diff(ranges) <= 1e-6) and ranges[-1] < ranges[0] - 0.1
        assert np.all(np.diff(means) < 0)
        assert np.all(np.diff(fog_fracs) >= 0) and fog_fracs[-1] > fog_fracs[0]


def test_fog_intensity_scale_fix(kitti_frame):
    """Raw [0, 1] intensities make almost every point a fog echo; scaled to 0-255 they do not
    (docs/reference-implementations.md, 'Fog: intensity scale')."""
    _, raw = simulate_fog(kitti_frame.points, 0.06, np.random.default_rng(0), intensity_scale=1.0)
    _, fixed = simulate_fog(kitti_frame.points, 0.06, np.random.default_rng(0))
    assert raw.mean() > 0.5 and fixed.mean() < 0.1


def test_fog_keeps_extra_channels_and_empty_cloud():
    rng = np.random.default_rng(3)
    pts = np.concatenate([_cloud(rng, 500, 2, 60)[:, :3], rng.uniform(0, 255, (500, 1)),
                          rng.integers(0, 32, (500, 1))], 1).astype(np.float32)
    out, _ = simulate_fog(pts, 0.06, rng, intensity_scale=1.0)
    assert out[:, 4].tobytes() == pts[:, 4].tobytes()
    assert out[:, 3].max() <= 255
    empty, mask = simulate_fog(np.zeros((0, 4), np.float32), 0.02, rng)
    assert empty.shape == (0, 4) and mask.shape == (0,)


# ----- LISA -----------------------------------------------------------------------------------------


def _lisa_direct(points, rate, model, rng, lp=LidarParams()):
    """LISA's per-point Monte Carlo, transcribed as written (the reference for the vectorized one)."""
    alpha = extinction_backscatter(model, rate)[0]
    lam, f = model.lam(rate), fresnel(model.refractive_index)
    density = model.density(rate, lp.d_min)
    labels, ranges = [], []
    for x, y, z, i in points.astype(np.float64):
        r = np.sqrt(x * x + y * y + z * z)
        bd = lambda d: 1e3 * np.tan(lp.divergence) * d  # noqa: E731
        n = 0
        if r > lp.r_min:
            mu = density * (np.pi / 3) * r * (1e-3 * bd(r) / 2) ** 2
            n = int(np.floor(mu) + (rng.random() < mu - np.floor(mu)))
        rp = r * rng.random(n) ** (1 / 3)
        rp = rp[rp > lp.r_min]
        p_hard = i * np.exp(-2 * alpha * r) / r**2
        p_max = 0.0
        if len(rp):
            d = lp.d_min - np.log(1 - rng.random(len(rp))) / lam
            pp = f * np.exp(-2 * alpha * rp) * np.minimum((d / bd(rp)) ** 2, 1) / rp**2
            j = int(pp.argmax())
            p_max, r_best = pp[j], rp[j]
        if p_hard < lp.p_min and p_max < lp.p_min:
            labels.append(LOST), ranges.append(0.0)
        elif p_hard < p_max:
            labels.append(SCATTERED), ranges.append(r_best)
        else:
            labels.append(OBJECT), ranges.append(r)
    return np.array(labels), np.array(ranges)


@pytest.mark.parametrize("model", [MARSHALL_PALMER, MARSHALL_GUNN], ids=["rain", "snow"])
def test_lisa_matches_direct_monte_carlo(model):
    rng = np.random.default_rng(11)
    pts = _cloud(rng, 1500, 1.0, 40.0)
    pts[:, 3] = rng.uniform(0, 0.3, len(pts)) ** 2  # dim targets: particles win often
    rate = 7.29
    direct = np.concatenate([_lisa_direct(pts, rate, model, np.random.default_rng(s))[0] for s in range(2)])
    runs = [lisa(pts, rate, model, np.random.default_rng(100 + s)) for s in range(8)]
    vect = np.concatenate([lab for _, lab in runs])
    for label in (LOST, OBJECT, SCATTERED):
        p_d, p_v = (direct == label).mean(), (vect == label).mean()
        se = np.sqrt(p_d * (1 - p_d) / len(direct) + p_v * (1 - p_v) / len(vect))
        assert abs(p_d - p_v) < 4.5 * se + 1e-3, (label, p_d, p_v)
    assert (vect == SCATTERED).mean() > 0.01  # the comparison exercised particle returns
    # particle echoes: between r_min and the target, same direction as the ray
    for out, lab in runs[:2]:
        s = lab == SCATTERED
        r_out, r_in = np.linalg.norm(out[s, :3], axis=1), np.linalg.norm(pts[s, :3], axis=1)
        assert np.all((r_out > 0.9) & (r_out <= r_in + 1e-4))
        cos = np.sum(out[s, :3] * pts[s, :3], axis=1) / (r_out * r_in)
        assert np.all(cos > 1 - 1e-6)


def test_lisa_lost_fraction_rises_with_rate(synthetic_frame, kitti_frame):
    rates = weather_entries.RATES
    for model in (MARSHALL_PALMER, MARSHALL_GUNN):
        synthetic = [np.mean(lisa(synthetic_frame.points, r, model, np.random.default_rng(0))[1] == LOST)
                     for r in rates]
        assert np.all(np.diff(synthetic) > 0), synthetic
        # on the real frame: the surface returns lost (no echo or a particle echo instead)
        real = [np.mean(lisa(kitti_frame.points, r, model, np.random.default_rng(0))[1] != OBJECT)
                for r in rates]
        assert np.all(np.diff(real) > 0), real


def test_lisa_object_returns_are_attenuated_in_place():
    rng = np.random.default_rng(5)
    pts = np.concatenate([_cloud(rng, 400, 2, 30)[:, :3], np.full((400, 1), 0.8), np.arange(400)[:, None]], 1)
    out, lab = lisa(pts.astype(np.float32), 3.125, MARSHALL_PALMER, rng)
    obj = lab == OBJECT
    assert obj.mean() > 0.9
    alpha = extinction_backscatter(MARSHALL_PALMER, 3.125)[0]
    r = np.linalg.norm(pts[obj, :3], axis=1)
    np.testing.assert_allclose(out[obj, 3], 0.8 * np.exp(-2 * alpha * r), rtol=1e-5)
    np.testing.assert_allclose(np.linalg.norm(out[obj, :3], axis=1), r, atol=0.05)  # 0.09/sqrt(2 snr) noise
    assert out[obj, 4].tolist() == pts[obj, 4].tolist()  # extra channel kept, order kept
    assert np.all(out[lab == LOST] == 0)
    with pytest.raises(ValueError, match="rate"):
        lisa(pts, 0.0, MARSHALL_PALMER, rng)


def test_lisa_degenerate_points():
    pts = np.array([[0, 0, 0, 0.5], [0, 0, 0, 0.0], [10, 0, 0, 0.0], [0.5, 0, 0, 0.2]], np.float32)
    out, lab = lisa(pts, 7.29, MARSHALL_PALMER, np.random.default_rng(0))
    # origin with reflectance: kept in place; zero reflectance: no echo above the floor (lost, unless a
    # particle answers); inside r_min: no particles, the object answers
    assert lab[0] == OBJECT and np.all(out[0, :3] == 0)
    assert lab[1] == LOST and lab[3] == OBJECT
    assert lab[2] in (LOST, SCATTERED)


def test_camera_parts_reject_non_uint8_images():
    bad = np.zeros((64, 64, 3), np.float32)
    for fn, arg in ((weather.snow_image, weather_entries.SNOW_LAYER[0]),
                    (weather.rain_image, weather_entries.RAIN_DENSITY[0]),
                    (weather.fog_image, weather_entries.FOG_FRACTAL[0]), (weather.sun_flare, 30)):
        with pytest.raises(ValueError, match="uint8"):
            fn(bad, arg, np.random.default_rng(0))


# ----- camera parts ---------------------------------------------------------------------------------


def test_kittic_tone_by_hand():
    image = np.full((4, 4, 3), 200, np.uint8)
    image[0, 0] = 0
    toned = weather.kittic_tone(image, 0.3, 0.7)
    # gray: 0.3*128 + 0.7*200 = 178.4 -> 178, 38.4 -> 38; value: * 256*0.7/178
    assert toned[1, 1].tolist() == [179] * 3
    assert toned[0, 0].tolist() == [int(38 * 256 * 0.7 / 178)] * 3
    assert weather.kittic_tone(image, 0.5, None)[1, 1].tolist() == [164] * 3


def test_fog_image_bounds_by_hand():
    rng = np.random.default_rng(0)
    assert not weather.fog_image(np.zeros((64, 96, 3), np.uint8), (2.0, 2.0), rng).any()  # max(x) = 0
    x, c = 100 / 255, 2.0
    out = weather.fog_image(np.full((64, 64, 3), 100, np.uint8), (c, 2.0), rng)
    # a square power-of-two image is the whole map, so the fractal spans exactly [0, 1]:
    # (x + c F) x / (x + c) spans [x^2 / (x + c), x]
    assert abs(int(out.min()) - int(255 * x * x / (x + c))) <= 1
    assert abs(int(out.max()) - 100) <= 1
    big = weather.fog_image(np.full((375, 1242, 3), 100, np.uint8), (c, 2.0), rng)
    assert int(big.min()) >= int(255 * x * x / (x + c)) - 1 and int(big.max()) <= 100


def test_plasma_fractal_level_by_hand_and_range():
    a = np.zeros((4, 4))
    a[0, 0], a[0, 2], a[2, 0], a[2, 2] = 1.0, 2.0, 3.0, 4.0
    weather._diamond_square_level(a, 2, 0.0, np.random.default_rng(0))
    assert a[1, 1] == pytest.approx(2.5)  # mean of the 4 corners
    assert a[0, 1] == pytest.approx((1 + 2 + a[1, 1] + a[3, 1]) / 4)  # corners left/right, centres up/down
    assert a[1, 0] == pytest.approx((1 + 3 + a[1, 1] + a[1, 3]) / 4)
    f = weather.plasma_fractal((375, 1242), 1.7, np.random.default_rng(1))
    assert f.shape == (375, 1242) and f.min() >= 0.0 and f.max() <= 1.0 and f.std() > 0.05
    whole = weather.plasma_fractal((128, 128), 1.7, np.random.default_rng(1))  # the map itself
    assert whole.min() == 0.0 and whole.max() == 1.0


def test_sun_flare_disc_and_brightening():
    image = np.full((375, 1242, 3), 80, np.uint8)
    for sigma in weather_entries.SUN_SIGMA:
        out, centre, radius = weather.sun_flare(image, sigma, np.random.default_rng(sigma))
        assert abs(radius - sigma * np.sqrt(2 * np.log(1.5 / 0.8))) <= 1.0  # weight 1.5 g > 0.8
        u, v = np.round(centre).astype(int)
        assert out[v, u].tolist() == [255, 255, 255]
        assert np.all(out.astype(int).max(axis=2) + out.min(axis=2) >= 160)  # never darker
        assert 0.25 * 1242 <= centre[0] <= 0.75 * 1242 and 0.30 * 375 <= centre[1] <= 0.45 * 375


def test_rain_image_blends_toward_drops_only():
    image = np.zeros((120, 400, 3), np.uint8)
    out = weather.rain_image(image, weather_entries.RAIN_DENSITY[4], np.random.default_rng(0))
    assert out.max() <= 240 and (out > 0).mean() > 0.05
    assert np.all(out[..., 0] == out[..., 1])  # gray drops


# ----- registry entries -----------------------------------------------------------------------------


def _checkerboard(shape=(375, 1242), lo=60, hi=190) -> np.ndarray:
    v, u = np.mgrid[0 : shape[0], 0 : shape[1]]
    return np.where((u + v) % 2 == 0, lo, hi).astype(np.uint8)[..., None].repeat(3, 2)


def _contrast_lost(clean: np.ndarray, out: np.ndarray) -> float:
    """1 - the regression slope of the output on a checkerboard input: smooth layers (fog
    fractal, flare, rain streaks) do not correlate with the 1-px pattern, so this measures how
    much of the image content the corruption washed out."""
    x, y = clean.astype(np.float64).ravel(), out.astype(np.float64).ravel()
    return 1.0 - np.cov(y, x)[0, 1] / x.var()


def _lidar_change(name: str, clean: Frame, out: Frame) -> float:
    """How much the points changed: lost intensity for snow / rain / fog, removed + moved for sun."""
    if name == "strong_sunlight":
        return float(len(clean.points) - len(out.points))
    return float(clean.points[:, 3].sum() - out.points[:, 3].sum())


@pytest.mark.parametrize("name", WEATHER)
def test_entry_registered_in_suites(name):
    entry = corrupt.info(name)
    assert entry.modality == "both" and sorted(entry.severities) == [1, 2, 3, 4, 5]
    assert name in corrupt.names("kitti-c") and name in corrupt.names("nuscenes-c")
    assert "Deviation" in entry.doc


@pytest.mark.parametrize("name", WEATHER)
def test_entry_changes_both_modalities_growing_with_severity(name, kitti_frame, wall_frame):
    frame = (wall_frame if name == "strong_sunlight" else kitti_frame).replace(images={"image_2": _checkerboard()})
    before = (frame.points.tobytes(), frame.images["image_2"].tobytes())
    outs = {s: corrupt.apply(frame, name, s, seed=3) for s in (1, 3, 5)}
    camera = [_contrast_lost(frame.images["image_2"], outs[s].images["image_2"]) for s in (1, 3, 5)]
    lidar = [_lidar_change(name, frame, outs[s]) for s in (1, 3, 5)]
    assert camera[0] > 0.01 and np.all(np.diff(camera) > 0), camera
    assert lidar[0] > 0 and np.all(np.diff(lidar) > 0), lidar
    for out in outs.values():
        assert out.calib is frame.calib and out.boxes is frame.boxes and out.labels is frame.labels
        assert out.meta == frame.meta and out.points.dtype == np.float32
        assert out.points.shape[1] == frame.points.shape[1]
    assert (frame.points.tobytes(), frame.images["image_2"].tobytes()) == before


def test_fog_camera_keeps_the_predicted_contrast():
    """imagecorruptions fog + KITTI-C gray: the image term is scaled by (1 - g) m / (m + c)."""
    image = _checkerboard((256, 256))
    m = 190 / 255
    for s in range(1, 6):
        c, _ = weather_entries.FOG_FRACTAL[s - 1]
        g = weather_entries.FOG_GRAY[s - 1]
        fogged = weather.fog_image(image, weather_entries.FOG_FRACTAL[s - 1], np.random.default_rng(s))
        out = weather.kittic_tone(fogged, g, None)
        assert 1 - _contrast_lost(image, out) == pytest.approx((1 - g) * m / (m + c), abs=0.01)


@pytest.mark.parametrize("name", WEATHER)
def test_entry_same_seed_same_bytes(name, synthetic_frame):
    a, b = (corrupt.apply(synthetic_frame, name, 4, seed=9) for _ in range(2))
    c = corrupt.apply(synthetic_frame, name, 4, seed=10)
    assert a.points.tobytes() == b.points.tobytes()
    assert a.images["image_2"].tobytes() == b.images["image_2"].tobytes()
    assert a.points.tobytes() != c.points.tobytes()
    assert a.images["image_2"].tobytes() != c.images["image_2"].tobytes()


@pytest.mark.parametrize("name", WEATHER)
def test_entry_camera_stream_independent_of_points(name, synthetic_frame):
    """The image realization does not depend on the point cloud (separate streams)."""
    fewer = synthetic_frame.replace(points=synthetic_frame.points[:100])
    a = corrupt.apply(synthetic_frame, name, 2, seed=1)
    b = corrupt.apply(fewer, name, 2, seed=1)
    assert a.images["image_2"].tobytes() == b.images["image_2"].tobytes()


@pytest.mark.parametrize("name", WEATHER)
def test_entry_empty_cloud_and_no_camera(name, synthetic_frame):
    empty = synthetic_frame.replace(points=np.zeros((0, 4), np.float32))
    out = corrupt.apply(empty, name, 3, seed=0)
    assert out.points.shape == (0, 4)
    assert out.images["image_2"].tobytes() != empty.images["image_2"].tobytes()
    lidar_only = synthetic_frame.replace(images={}, calib=None)
    out = corrupt.apply(lidar_only, name, 3, seed=0)
    assert out.images == {} and out.points.tobytes() != lidar_only.points.tobytes()
    uncalibrated = synthetic_frame.replace(calib=None)
    out = corrupt.apply(uncalibrated, name, 3, seed=0)
    assert out.points.tobytes() != uncalibrated.points.tobytes()
    assert out.images["image_2"].tobytes() != uncalibrated.images["image_2"].tobytes()


def test_sunlight_removes_exactly_the_points_under_the_disc(wall_frame):
    out = corrupt.apply(wall_frame, "strong_sunlight", 5, seed=2)
    # re-derive the sun from the same camera stream and check the removed set
    _, camera_rng = frames.split_rng(corrupt.rng_for(2, "wall", "strong_sunlight", 5, "both"))
    _, centre, radius = weather.sun_flare(wall_frame.images["image_2"], 70, camera_rng)
    uv, depth = wall_frame.calib.lidar_to_img(wall_frame.points)
    under = (depth >= 0) & (np.linalg.norm(uv - centre, axis=1) < radius)
    assert under.sum() > 100
    assert len(out.points) == len(wall_frame.points) - under.sum()
    moved = np.any(out.points != wall_frame.points[~under], axis=1)
    assert moved.sum() == int(0.020 * (~under).sum())  # N(0, 3^2) on 2 % of the kept points
    assert np.all(out.points[:, 3] == wall_frame.points[~under][:, 3])  # xyz only


def test_sunlight_lidar_only_variant_touches_the_stated_share(synthetic_frame):
    frame = synthetic_frame.replace(images={}, calib=None)
    for severity, ratio in zip(range(1, 6), weather_entries.GLARE_RATIO):
        out = corrupt.apply(frame, "strong_sunlight", severity, seed=1)
        changed = np.any(out.points != frame.points, axis=1)
        assert changed.sum() == int(ratio * len(frame.points))
        assert np.all(np.any(out.points[changed, :4] != frame.points[changed, :4], axis=1))


def test_nuscenes_frame_intensity_scale_and_front_camera():
    frame = read_sample_info(NUSCENES_FIXTURES / "sample_info.json", load_images=True)
    frame = frame.replace(images={k: frame.images[k] for k in ("CAM_FRONT", "CAM_BACK")})
    assert frames.intensity_max(frame) == 255.0
    fogged = corrupt.apply(frame, "fog", 5, seed=0)
    assert fogged.points[:, 3].max() > 1.5  # stays on the 0-255 scale
    assert fogged.points[:, 4].tobytes() == frame.points[:, 4].tobytes()
    rained = corrupt.apply(frame, "rain", 3, seed=0)
    assert rained.points[:, 3].max() > 1.5 and len(rained.points) > 0.5 * len(frame.points)
    sun = corrupt.apply(frame, "strong_sunlight", 5, seed=0)
    assert sun.images["CAM_BACK"] is frame.images["CAM_BACK"]
    assert sun.images["CAM_FRONT"].tobytes() != frame.images["CAM_FRONT"].tobytes()

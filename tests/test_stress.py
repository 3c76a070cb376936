"""Numerical stress (issue 6, deliverable 5): the numerics at their edges, against exact answers.

Every case compares with an exact (closed-form, or independently integrated) answer
and states its tolerance; finiteness alone is never the criterion.

* **Differentiation** of an exact ODE trajectory (``v' = -v / tau``) with two million
  frames at 40 kHz: almost noise-free (1e-9 m), the whole problem scaled by 1e3 (the
  derivatives must scale to rounding), float32 against float64 input (they must agree
  to the float32 quantisation carried through the filter), and the acceleration at
  the two ends of a noise-free series.
* **G^2** on saturated frames, on full-range step edges of every integer dtype (the
  stencil's exact analytic value), float32 against float64, and summed over the
  force regions of a pose.
* **Force law** with nearly collinear (or identical) v^2 across trajectories: a
  correct answer with an honest standard error, or the bin declined with a reason;
  mass, speed and depth scaled over twelve decades.
* **ln|theta|** with theta crossing zero, exact zeros, values of 1e-12 rad and
  denormals: lambda+ exact on the exponential part.
* **Very flat and very long noses** (triangles s = 1e-6 and 50, ellipses with
  L/W = 1e-6 .. 1e3): area, centre of mass, moment of inertia, shape factor, J1,
  Gamma and the lambda roots against closed forms or quadrature.
"""

from __future__ import annotations

import math
from fractions import Fraction

import numpy as np
import pytest
from scipy import signal, stats
from scipy.integrate import quad

from photoimpact.fit.forcelaw import TrajectorySamples, fit_force_law
from photoimpact.fit.rotation import fit_rotation
from photoimpact.geometry import TIP_ARC_SEGMENTS, IntruderGeometry, nose_area_m2
from photoimpact.kinematics import (BUTTER_ORDER, DEFAULT_ACCEL_NOISE_FRACTION,
                                    default_cutoff_hz, derivative_noise, differentiate)
from photoimpact.model import (PAPER_B0_KG_M2, TipLaw, predict, shape_factor,
                               shape_factor_ellipse, shape_factor_triangle)
from photoimpact.regions import regions_for_frame
from photoimpact.scene import Intruder, Photoelastic
from photoimpact.stages import g2 as g2_stage
from photoimpact.synth import photoelastic as g2_synth

EPS64 = np.finfo(np.float64).eps
EPS32 = float(np.finfo(np.float32).eps)

# ============================================================================ kinematics

FPS = 40000.0
#: Two million frames: 50 s at 40 kHz (far beyond any recording; ~1 s per pass).
N_LONG = 2_000_000
#: The trajectory: linear drag, v' = -v / TAU_S, from V0 at z = 0 (exact solution).
V0_M_S, TAU_S = 3.0, 10.0
#: Almost exact positions [m].
NOISE_TINY_M = 1.0e-9
#: The scale of the scaled copy (metres -> millimetres).
SCALE = 1.0e3
#: Samples at each end left out of the "interior" statistics (the end fits' reach).
N_END = 1000
#: Largest error in units of the predicted noise RMS: the smoothed noise has about
#: n (2 f_c / fps) ~ 1e5 independent values here, whose maximum is ~4.5 sigma.
MAX_SIGMAS = 6.0
#: Rounding floor of the derivatives: np.gradient of a smoothed series holding values
#: up to R carries ~eps R per sample, i.e. ~eps R fps per derivative; this many units.
ROUNDING_UNITS = 16.0


def _exact(t):
    z = V0_M_S * TAU_S * -np.expm1(-t / TAU_S)
    v = V0_M_S * np.exp(-t / TAU_S)
    return z, v, -v / TAU_S


@pytest.fixture(scope="module")
def long_run():
    """The long trajectory with 1e-9 m noise, differentiated with the default cutoff."""
    t = np.arange(N_LONG) / FPS
    z, v, a = _exact(t)
    zn = z + np.random.default_rng(2024).normal(0.0, NOISE_TINY_M, N_LONG)
    zs, vs, acc, info = differentiate(t, zn, FPS, return_info=True)
    return dict(t=t, z=z, v=v, a=a, zn=zn, zs=zs, vs=vs, acc=acc, info=info)


def test_millions_of_frames_almost_exact(long_run):
    r = long_run
    info = r["info"]
    inner = slice(N_END, -N_END)
    assert info["noise"] == pytest.approx(NOISE_TINY_M, rel=0.01)
    fc = info["cutoff_hz"]
    # the cutoff is the documented rule at the measured noise and scale (fixed point to 1 %)
    assert fc == pytest.approx(default_cutoff_hz(FPS, info["noise"], info["accel_scale"]),
                               rel=0.011)
    sig_v = derivative_noise(NOISE_TINY_M, fc, FPS, 1)
    sig_a = derivative_noise(NOISE_TINY_M, fc, FPS, 2)
    ev, ea = r["vs"] - r["v"], r["acc"] - r["a"]
    # the errors are the filtered noise, as predicted, and nothing else
    assert np.sqrt(np.mean(ev[inner] ** 2)) == pytest.approx(sig_v, rel=0.05)
    assert np.sqrt(np.mean(ea[inner] ** 2)) == pytest.approx(sig_a, rel=0.05)
    # ... which is the default's promise: its fraction of the acceleration scale
    a_max = V0_M_S / TAU_S
    assert sig_a == pytest.approx(DEFAULT_ACCEL_NOISE_FRACTION * info["accel_scale"], rel=0.02)
    assert a_max <= info["accel_scale"] <= a_max + MAX_SIGMAS * sig_a
    assert np.abs(ev[inner]).max() < MAX_SIGMAS * sig_v
    assert np.abs(ea[inner]).max() < MAX_SIGMAS * sig_a
    # the ends (fitted, not filtered through) within twice the interior's bound
    assert np.abs(ev).max() < 2 * MAX_SIGMAS * sig_v
    assert np.abs(ea).max() < 2 * MAX_SIGMAS * sig_a
    assert np.abs(r["zs"] - r["z"]).max() < 2 * MAX_SIGMAS * derivative_noise(
        NOISE_TINY_M, fc, FPS, 0) + 2 * NOISE_TINY_M


def test_scaled_copy_scales_exactly(long_run):
    """The whole problem in millimetres: same cutoff, derivatives x 1e3 to rounding."""
    r = long_run
    zs, vs, acc, info = differentiate(r["t"], SCALE * r["zn"], FPS, return_info=True)
    # the noise estimate sees the scaled data's own rounding (1e-9 m on 30 m is 1e-6 ulp
    # relative): the cutoff, a fifth root of it, agrees to ~1e-5
    assert info["noise"] == pytest.approx(SCALE * r["info"]["noise"], rel=1e-5)
    assert info["cutoff_hz"] == pytest.approx(r["info"]["cutoff_hz"], rel=1e-4)
    spread = float(np.abs(r["zn"] - np.median(r["zn"])).max())      # what is filtered
    # the IIR recursion's round-off gain on the filtered values, ~(fps / 2 pi f_c)^2
    gain = (FPS / (2 * math.pi * info["cutoff_hz"])) ** 2
    assert np.abs(zs / SCALE - r["zs"]).max() <= ROUNDING_UNITS * gain * EPS64 * spread
    assert np.abs(vs / SCALE - r["vs"]).max() <= ROUNDING_UNITS * EPS64 * spread * FPS
    assert np.abs(acc / SCALE - r["acc"]).max() <= ROUNDING_UNITS * EPS64 * spread * FPS ** 2


def _impulse_l1(fc, k):
    """l1 norm of the k-th derivative of the zero-phase Butterworth's impulse response
    (the largest output for an input bounded by 1: the filter's BIBO gain)."""
    sos = signal.butter(BUTTER_ORDER, fc, fs=FPS, output="sos")
    x = np.zeros(40001)
    x[20000] = 1.0
    h = signal.sosfiltfilt(sos, x)
    for _ in range(k):
        h = np.gradient(h, 1.0 / FPS)
    return float(np.abs(h).sum())


def test_float32_input_agrees_to_its_quantisation(long_run):
    r = long_run
    z32 = r["z"].astype(np.float32)
    q = float(np.sqrt(np.mean((z32.astype(np.float64) - r["z"]) ** 2)))   # rounding "noise"
    # ~ ulp / sqrt(12) over the range: ulp = EPS32 * 16 for most of it (16-30 m)
    assert 0.1 * EPS32 * r["z"].max() < q < 0.3 * EPS32 * r["z"].max()
    fc = 200.0
    out64 = differentiate(r["t"], r["z"], FPS, cutoff_hz=fc)
    out32 = differentiate(r["t"].astype(np.float32), z32, FPS, cutoff_hz=fc)
    inner = slice(N_END, -N_END)
    assert np.abs(out32[0] - out64[0]).max() <= EPS32 * np.abs(r["z"]).max()
    ulp = float(np.spacing(np.float32(np.abs(r["z"]).max())))
    for k in (1, 2):
        d = out32[k] - out64[k]
        assert np.all(np.isfinite(d))
        # on the whole, float32 rounding is white noise carried through the filter ...
        sig = derivative_noise(q, fc, FPS, k)
        assert np.sqrt(np.mean(d[inner] ** 2)) == pytest.approx(sig, rel=0.3)
        # ... but where v dt is a whole number of ulps the rounding error drifts slowly
        # and passes the low-pass (up to 20 sigma here): the bound is the worst case of an
        # error of at most ulp / 2, i.e. ulp / 2 times the l1 norm of the filter's
        # k-th derivative impulse response
        worst = ulp / 2 * _impulse_l1(fc, k)
        assert np.abs(d[inner]).max() <= worst
        assert np.abs(d).max() <= 2 * worst                  # the end fits
    # with the default cutoff, the quantisation is measured as noise and beaten down to
    # the documented fraction of the acceleration scale
    zs, vs, acc, info = differentiate(r["t"], z32, FPS, return_info=True)
    assert info["noise"] == pytest.approx(q, rel=0.3)
    sig_a = derivative_noise(info["noise"], info["cutoff_hz"], FPS, 2)
    assert sig_a == pytest.approx(DEFAULT_ACCEL_NOISE_FRACTION * info["accel_scale"], rel=0.02)
    assert np.sqrt(np.mean((acc - r["a"])[inner] ** 2)) < 1.3 * sig_a
    assert np.sqrt(np.mean((vs - r["v"])[inner] ** 2)) < 1.3 * derivative_noise(
        info["noise"], info["cutoff_hz"], FPS, 1)


#: Ends of a noise-free series: the acceleration within this fraction of its scale.
END_ACCEL_REL = 1.0e-3


@pytest.mark.parametrize("case", ["drag_ode", "fast_slow_parabola"])
def test_noise_free_ends_are_exact(case):
    """The acceleration at the first and last samples of exact data.

    A series that starts or ends on a slope v makes the filter start up from a
    constant state; the start-up transient, differentiated twice, must not reach the
    ends (here v / |a| = 10 s: a slow deceleration from a high speed).
    """
    n = 200_000
    t = np.arange(n) / FPS
    if case == "drag_ode":
        z, v, a = _exact(t)
    else:
        z, v, a = 30.0 * t - 1.5 * t * t, 30.0 - 3.0 * t, np.full(n, -3.0)
    zs, vs, acc = differentiate(t, z, FPS, cutoff_hz=1000.0)
    scale = float(np.abs(a).max())
    floor = ROUNDING_UNITS * EPS64 * float(np.abs(z - np.median(z)).max()) * FPS ** 2
    assert np.abs(acc - a).max() <= END_ACCEL_REL * scale + floor
    assert np.abs(vs - v).max() <= 1e-6 * float(np.abs(v).max())


def test_float32_time_stamps_infer_the_frame_rate():
    """float32 time stamps of a 10 s recording (1e-6 s resolution at the end, 4 % of a
    frame, so their steps vary by 8 %): uniform to their precision, so the frame rate
    inferred from them must be right (0.1 % off would move v by 3e-3 m/s)."""
    n = 400_000
    t = np.arange(n) / FPS
    z, v, a = _exact(t)
    zs, vs, acc, info = differentiate(t.astype(np.float32), z, cutoff_hz=500.0,
                                      return_info=True)
    assert np.abs(vs - v)[N_END:-N_END].max() < 1e-6 * V0_M_S


# ============================================================================ G^2

G2_FUNCS = [pytest.param(g2_stage.g2_image, id="stages"),
            pytest.param(g2_synth.g2_image, id="synth")]
#: (dtype, low, high): full-range steps of every integer dtype, 12-bit and 8-bit frames.
STEP_CASES = [(np.uint8, 0, 255), (np.uint16, 0, 4095), (np.uint16, 0, 65535),
              (np.int8, -128, 127), (np.int16, -32768, 32767),
              (np.int32, -2 ** 31, 2 ** 31 - 1), (np.uint32, 0, 2 ** 32 - 1),
              (np.int64, -2 ** 53, 2 ** 53), (np.uint64, 0, 2 ** 53),
              (np.float32, 0.0, 65535.0), (np.float64, -1e150, 1e150)]
STEP_IDS = [f"{np.dtype(d).name}-{hi:g}" for d, _, hi in STEP_CASES]
FRAME = (48, 64)


def _step_g2(kind: str, shape, k: int, d) -> np.ndarray:
    """Exact G^2 (interior, shape - 2) of a step of height ``d`` at ``k``.

    ``vertical``: columns >= k are high; pixels u = k-1 and k see it in the horizontal
    difference and both diagonals: (1/4 + 1/8 + 1/8) d^2 = d^2 / 2.
    ``diagonal``: pixels with r + u >= k are high; with s = r + u - k, s = -1 and 0 see
    it in the horizontal, vertical and one diagonal difference (5/8 d^2), s = -2 and 1
    only in that diagonal (1/8 d^2). Values in exact rational arithmetic.
    """
    h, w = shape
    r, u = np.mgrid[1:h - 1, 1:w - 1]
    d2 = Fraction(d) ** 2
    out = np.zeros((h - 2, w - 2))
    if kind == "vertical":
        out[(u == k - 1) | (u == k)] = float(d2 / 2)
    else:
        s = r + u - k
        out[(s == -1) | (s == 0)] = float(d2 * Fraction(5, 8))
        out[(s == -2) | (s == 1)] = float(d2 / 8)
    return out


def _step_image(kind: str, shape, k: int, dtype, lo, hi) -> np.ndarray:
    h, w = shape
    r, u = np.mgrid[0:h, 0:w]
    high = (u >= k) if kind == "vertical" else (r + u >= k)
    return np.where(high, np.array(hi, dtype=dtype), np.array(lo, dtype=dtype)).astype(dtype)


@pytest.mark.parametrize("g2", G2_FUNCS)
@pytest.mark.parametrize("dtype, level", [(np.uint16, 4095), (np.uint16, 65535),
                                          (np.uint8, 255), (np.float32, 65535.0)])
def test_g2_of_saturated_frame_is_zero(g2, dtype, level):
    out = g2(np.full(FRAME, level, dtype))
    assert out.shape == (FRAME[0] - 2, FRAME[1] - 2)
    assert np.array_equal(out, np.zeros_like(out))


@pytest.mark.parametrize("g2", G2_FUNCS)
@pytest.mark.parametrize("kind", ["vertical", "diagonal", "antidiagonal", "horizontal"])
@pytest.mark.parametrize("dtype, lo, hi", STEP_CASES, ids=STEP_IDS)
def test_g2_of_full_range_step_is_exact(g2, kind, dtype, lo, hi):
    base = "vertical" if kind in ("vertical", "horizontal") else "diagonal"
    shape = FRAME[::-1] if kind == "horizontal" else FRAME
    k = shape[1] // 2 if base == "vertical" else (shape[0] + shape[1]) // 2
    img = _step_image(base, shape, k, dtype, lo, hi)
    d = (int(hi) - int(lo)) if np.issubdtype(dtype, np.integer) else float(hi) - float(lo)
    expected = _step_g2(base, shape, k, d)
    if kind == "horizontal":                 # the stencil is symmetric under transposition
        img, expected = img.T, expected.T
    elif kind == "antidiagonal":             # ... and under reflection (the diagonals swap)
        img, expected = img[:, ::-1], expected[:, ::-1]
    out = g2(np.ascontiguousarray(img))
    want_dtype = np.float32 if (dtype == np.float32 and g2 is g2_stage.g2_image) else np.float64
    assert out.dtype == want_dtype
    if out.dtype == np.float32:
        # float32 input stays float32: the differences are exact, one rounding per term
        assert np.allclose(out, expected, rtol=4 * EPS32, atol=0)
    elif abs(d) <= 2 ** 26:
        # 26-bit differences: every square and weighted sum is exact in float64
        assert np.array_equal(out, expected)
    else:
        assert np.allclose(out, expected, rtol=4 * EPS64, atol=0)


def test_g2_uint8_step_would_wrap_in_its_own_dtype():
    """The exact 8-bit answer differs from the wrapped uint8 arithmetic other tools do."""
    img = _step_image("vertical", FRAME, 32, np.uint8, 0, 255)
    wrapped = (img[1:-1, 2:] - img[1:-1, :-2]) ** 2          # uint8: 255^2 mod 256 = 1
    assert wrapped.max() == 1
    out = g2_stage.g2_image(img)
    assert out.max() == 0.5 * 255.0 ** 2
    assert np.array_equal(out, g2_stage.g2_image(img.astype(np.float64)))


@pytest.mark.parametrize("g2", G2_FUNCS)
@pytest.mark.parametrize("amplitude", [1.0, 65535.0])
def test_g2_float32_against_float64(g2, amplitude):
    """A flattened frame (fringes on uneven light, noise, negative values): the float32
    result is the float64 one of the same values to float32 rounding."""
    rng = np.random.default_rng(5)
    r, u = np.mgrid[0:96, 0:128]
    img = amplitude * (0.8 + 0.3 * np.sin(0.9 * u) * np.cos(0.7 * r) ** 2
                       + 0.002 * u + rng.normal(0, 0.05, r.shape) - 0.1)
    img32 = img.astype(np.float32)
    g64 = g2(img32.astype(np.float64))
    g32 = g2(img32)
    assert np.all(np.isfinite(g32))
    # sum of four non-negative terms, each a product of two rounded differences
    assert np.all(np.abs(g32.astype(np.float64) - g64) <= 4 * EPS32 * g64 + 1e-300)
    assert np.abs(g32.astype(np.float64).sum() / g64.sum() - 1) < 4 * EPS32


@pytest.fixture(scope="module")
def nose_regions():
    """Force regions of the paper's s = 1 triangle on a 256 x 584 frame."""
    geom = IntruderGeometry(Intruder("triangle", 0.0965, 0.0107, 0.219, slope=1.0,
                                     tip_radius_m=0.0015))
    shape = (256, 584)
    regs = regions_for_frame(geom, 292.0, 60.0, 0.05, 5.0e-4, 5.2e-3, shape,
                             names=("left", "right", "tip"))
    assert all(regs[n].n_px > 0 for n in ("left", "right", "tip"))
    return shape, regs


#: A calibration curve whose top (G^2 = 9) every step edge exceeds by far.
STRESS_CALIBRATION = Photoelastic(newton_per_g2=None, curve_g2=(1.0, 4.0, 9.0),
                                  curve_force_N=(1.0, 2.0, 3.0), g2_range=(0.0, 9.0),
                                  patch_px=10.0)


@pytest.mark.parametrize("dtype, lo, hi", [(np.uint16, 0, 65535), (np.uint16, 0, 4095),
                                           (np.uint8, 0, 255), (np.int32, -2 ** 31, 2 ** 31 - 1),
                                           (np.float32, 0.0, 65535.0)],
                         ids=["uint16", "uint12", "uint8", "int32", "float32"])
def test_region_forces_on_saturated_and_step_frames(nose_regions, dtype, lo, hi):
    shape, regs = nose_regions
    # saturated everywhere: no G^2, no force
    for level in (lo, hi):
        res = g2_stage.region_forces(np.full(shape, level, dtype), regs, STRESS_CALIBRATION)
        for name in ("left", "right", "tip"):
            assert res[name].g2_sum == 0.0 and res[name].force_N == 0.0
            assert not res[name].out_of_range
    # a saturated step through the left band (column 250) and one through the tip (row 219),
    # the full range (no clipping of negative values) and clipped at 0 (the default for
    # flattened frames: negative values are noise)
    for clip in (False, True):
        _check_step_regions(shape, regs, dtype, lo, hi, clip)


def _check_step_regions(shape, regs, dtype, lo, hi, clip):
    base = max(lo, 0) if clip else lo
    d = (int(hi) - int(base)) if np.issubdtype(dtype, np.integer) else float(hi) - float(base)
    for kind, k in (("vertical", 250), ("horizontal", 219)):
        if kind == "vertical":
            img, exp = _step_image("vertical", shape, k, dtype, lo, hi), \
                _step_g2("vertical", shape, k, d)
        else:
            img = _step_image("vertical", shape[::-1], k, dtype, lo, hi).T
            exp = _step_g2("vertical", shape[::-1], k, d).T
        full = np.zeros(shape)
        full[1:-1, 1:-1] = exp
        res = g2_stage.region_forces(np.ascontiguousarray(img), regs, STRESS_CALIBRATION,
                                     method="region", clip_negative=clip)
        # the sections are measured on the nose band and split at the tip window
        nose = regs["nose"]
        apex, left_first, half = nose.split
        b1, b2 = int(round(apex - half)), int(round(apex + half))
        bins = np.floor(nose.arc()[nose.mask])
        g2_px = full[nose.rows, nose.cols][nose.mask]
        first, last = ("left", "right") if left_first else ("right", "left")
        parts = {first: bins < b1, "tip": (bins >= b1) & (bins < b2), last: bins >= b2}
        for name in ("left", "right", "tip"):
            want = float(g2_px[parts[name]].sum())
            got = res[name]
            assert got.g2_sum == pytest.approx(want, rel=8 * EPS64, abs=0)
            # one patch, far above the curve: the secant of its last two points
            force = 3.0 + (want - 9.0) * (1.0 / 5.0) if want > 0 else 0.0
            assert got.force_N == pytest.approx(force, rel=1e-12, abs=0)
            assert math.isfinite(got.fz_up_N)
            assert got.out_of_range == (want > 9.0)
        hit = "left" if kind == "vertical" else "tip"
        assert res[hit].g2_sum > 0


# ============================================================================ force law

MASS_KG, G_M_S2 = 0.219, 9.81
F0_N, K_N_M, H0_KG_M = 0.5, 40.0, 0.4
Z_PLATEAU_M = 0.01


def _trajectories(rel_dv, sigma_N=0.0, *, n_traj=6, seed=0, m_scale=1.0, v_scale=1.0,
                  z_scale=1.0, samples=2000):
    """Exact samples of m (g - a) = f0 + k z + h0 v^2 (+ noise), v_i = (4 - 2z)(1 + i rel_dv).

    Scaled copies: mass x ``m_scale`` (loads too), speeds x ``v_scale`` (h / v_scale^2),
    depths x ``z_scale`` (k / z_scale); the truth in the scaled units is returned.
    """
    rng = np.random.default_rng(seed)
    out = []
    for i in range(n_traj):
        zu = np.linspace(0.0, 0.05, samples)
        vu = (4.0 - 2.0 * zu) * (1.0 + rel_dv * i)
        load = F0_N + K_N_M * zu + H0_KG_M * vu * vu + sigma_N * rng.standard_normal(samples)
        out.append(TrajectorySamples(zu * z_scale, vu * v_scale, G_M_S2 - load / MASS_KG))
    truth = dict(mass=MASS_KG * m_scale, f0=F0_N * m_scale, k=K_N_M * m_scale / z_scale,
                 h=H0_KG_M * m_scale / v_scale ** 2)
    return out, truth


def _fit(samples, truth, z_scale=1.0, **kw):
    kw.setdefault("detect_plateau", False)
    return fit_force_law(samples, truth["mass"], G_M_S2, bin_width_m=0.005 * z_scale,
                         z_plateau_m=Z_PLATEAU_M * z_scale, **kw)


@pytest.mark.parametrize("rel_dv", [1e-16, 1e-13, 1e-10, 1e-6, 1e-3])
@pytest.mark.parametrize("sigma_N", [0.0, 1e-3])
def test_force_law_nearly_collinear_is_correct_or_honest(rel_dv, sigma_N):
    """Speeds equal to 1e-16 .. 1e-3 (spread check off): every fitted bin is finite and
    its error covers the truth; the fit never claims a precision it does not have."""
    samples, truth = _trajectories(rel_dv, sigma_N)
    law = _fit(samples, truth, min_v2_range_m2_s2=0.0)
    assert len(law.z_m) > 0
    for h, h_err, f, f_err, z in zip(law.h_kg_m, law.h_err_kg_m, law.f_N, law.f_err_N,
                                     law.z_m):
        assert np.isfinite([h, h_err, f, f_err]).all()
        assert h_err > 0 and f_err > 0
        # t with 4 degrees of freedom: |t| < 8.6 with probability 0.999
        assert abs(h - truth["h"]) < 8.6 * h_err
        assert abs(f - (truth["f0"] + truth["k"] * z)) < 8.6 * f_err
    assert np.isfinite(law.h0_kg_m) and law.h0_err_kg_m > 0
    assert abs(law.h0_kg_m - truth["h"]) < 6 * law.h0_err_kg_m
    if rel_dv >= 1e-10 and sigma_N == 0.0:
        assert np.allclose(law.h_kg_m, truth["h"], rtol=1e-4)       # exact data: exact answer


def test_force_law_nearly_collinear_errors_have_their_nominal_coverage():
    """400 bins of noisy, nearly collinear (1e-5) speeds: the standard errors are right."""
    t_values, errors = [], []
    for seed in range(40):
        samples, truth = _trajectories(1e-5, 0.05, seed=seed)
        law = _fit(samples, truth, min_v2_range_m2_s2=0.0)
        t_values.append((law.h_kg_m - truth["h"]) / law.h_err_kg_m)
        errors.append(law.h_err_kg_m)
    t_values = np.concatenate(t_values)
    # the errors are large, as they must be: a 1e-5 spread pins nothing
    assert np.median(np.concatenate(errors)) > 5 * truth["h"]
    assert len(t_values) == 400
    inside = np.mean(np.abs(t_values) < stats.t.ppf(0.975, df=4))
    assert 0.92 <= inside <= 0.98            # 95 % +- 3 binomial sigmas


def test_force_law_identical_speeds_are_declined_with_a_reason():
    """All trajectories with the same v at every depth: no slope exists; even with the
    spread threshold off, every bin is left out and counted, and h0 is unknown."""
    samples, truth = _trajectories(0.0)
    for min_range in (0.0, 0.25):
        law = _fit(samples, truth, min_v2_range_m2_s2=min_range)
        assert len(law.z_m) == 0
        assert law.n_bins_no_spread >= 10
        assert math.isnan(law.h0_kg_m)
        assert any("spread" in m for m in law.messages)


@pytest.mark.parametrize("m_scale, v_scale, z_scale",
                         [(1e-6, 1.0, 1.0), (1e6, 1.0, 1.0), (1.0, 1e-3, 1.0),
                          (1.0, 1e3, 1.0), (1.0, 1.0, 1e-4), (1.0, 1.0, 1e4),
                          (1e6, 1e3, 1e4), (1e-6, 1e-3, 1e-4)])
def test_force_law_huge_and_small_scales(m_scale, v_scale, z_scale):
    samples, truth = _trajectories(0.125, m_scale=m_scale, v_scale=v_scale, z_scale=z_scale)
    # the spread threshold is absolute (m^2/s^2): at mm/s speeds the default declines all
    if v_scale < 1.0:
        law = _fit(samples, truth, z_scale)
        assert len(law.z_m) == 0 and any("spread" in m for m in law.messages)
    law = _fit(samples, truth, z_scale, min_v2_range_m2_s2=0.25 * v_scale ** 2)
    assert len(law.z_m) == 10
    assert np.allclose(law.h_kg_m, truth["h"], rtol=1e-9)
    assert np.allclose(law.f_N, truth["f0"] + truth["k"] * law.z_m, rtol=1e-9)
    assert law.h0_kg_m == pytest.approx(truth["h"], rel=1e-9)
    assert np.all(np.isfinite(law.h_err_kg_m)) and np.all(law.h_err_kg_m < 1e-9 * truth["h"])


# ============================================================================ ln theta

LAMBDA_PER_M = 30.0
V_ROT_M_S = 4.0
N_ROT = 1500                     # 37.5 ms at 40 kHz, z from 0 to 0.15 m
K_QUIET = 500                    # samples before the growth


def _rotation_data():
    t = np.arange(N_ROT) / FPS
    z = V_ROT_M_S * t
    return t, z, np.full(N_ROT, V_ROT_M_S), 2e-3 * np.exp(LAMBDA_PER_M * z)


def _quiet(kind):
    i = np.arange(K_QUIET)
    if kind == "sign_changes_and_zeros":
        q = 1e-12 * np.sin(0.7 * i)
        q[::7] = 0.0
        return q
    if kind == "exact_zeros":
        return np.zeros(K_QUIET)
    if kind == "alternating_1e-12":
        return 1e-12 * (-1.0) ** i
    if kind == "denormals":
        return 1e-310 * np.sin(i)
    if kind == "missing":
        return np.full(K_QUIET, np.nan)
    raise ValueError(kind)


@pytest.mark.parametrize("sign", [1.0, -1.0])
@pytest.mark.parametrize("kind", ["sign_changes_and_zeros", "exact_zeros", "alternating_1e-12",
                                  "denormals", "missing"])
def test_lambda_fit_after_tiny_and_zero_tilts(kind, sign):
    t, z, v, th = _rotation_data()
    th = th.copy()
    th[:K_QUIET] = _quiet(kind)
    fit = fit_rotation(t, z, sign * th, v, v0_m_s=V_ROT_M_S)
    assert fit.measured, fit.reason
    assert np.all(np.isfinite(fit.ln_theta))
    assert fit.lambda_plus_per_m == pytest.approx(LAMBDA_PER_M, rel=1e-9)
    assert 0 < fit.lambda_err_per_m < 1e-9 * LAMBDA_PER_M
    # the window is the whole exponential part above the floor
    zw = fit.z_m[fit.window]
    assert zw.min() >= z[K_QUIET] and np.all(np.abs(th[np.isin(z, zw)]) > fit.floor_rad)


@pytest.mark.parametrize("sign", [1.0, -1.0])
def test_lambda_fit_through_a_zero_crossing(sign):
    """theta = A e^{lambda+ z} - B e^{lambda- z}: tilted one way, crossing zero, growing the
    other way. The fit starts after the crossing; the decaying mode left in the window
    perturbs ln|theta| by at most delta, hence the slope by at most ~3 delta / (window)."""
    t, z, v, _ = _rotation_data()
    lam_minus, a_amp, b_amp = -150.0, 2e-3, 2e-2
    th = a_amp * np.exp(LAMBDA_PER_M * z) - b_amp * np.exp(lam_minus * z)
    assert th[0] < 0 < th[-1]
    fit = fit_rotation(t, z, sign * th, v, v0_m_s=V_ROT_M_S)
    assert fit.measured, fit.reason
    zw = fit.z_m[fit.window]
    z_cross = math.log(b_amp / a_amp) / (LAMBDA_PER_M - lam_minus)
    assert zw.min() > z_cross
    delta = float((b_amp / a_amp * np.exp((lam_minus - LAMBDA_PER_M) * zw)).max())
    assert delta < 0.01
    assert abs(fit.lambda_plus_per_m - LAMBDA_PER_M) <= 3 * delta / np.ptp(zw) + 1e-9


@pytest.mark.parametrize("theta", [np.zeros(N_ROT), 1e-12 * np.sin(np.arange(N_ROT)),
                                   1e-300 * np.ones(N_ROT)], ids=["zeros", "1e-12", "1e-300"])
def test_no_rotation_gives_a_reason_not_a_number(theta):
    t, z, v, _ = _rotation_data()
    fit = fit_rotation(t, z, theta, v, v0_m_s=V_ROT_M_S)
    assert not fit.measured and "does not rotate" in fit.reason
    assert math.isnan(fit.lambda_plus_per_m)


@pytest.mark.parametrize("where", ["inside", "last"])
def test_sub_floor_glitches_do_not_hide_the_exponential_part(where):
    """A 1e-12 rad sample of the opposite sign (or an exact zero) amid a tilt of 0.01-0.2 rad
    is below any noise floor, like the zeros the fit already ignores: lambda+ must not
    depend on whether such a sample is 0.0 or -1e-12."""
    t, z, v, th = _rotation_data()
    idx = np.arange(700, N_ROT, 50) if where == "inside" else np.array([N_ROT - 1])
    fits = []
    for value in (0.0, -1e-12):
        g = th.copy()
        g[idx] = value
        fit = fit_rotation(t, z, g, v, v0_m_s=V_ROT_M_S)
        assert fit.measured, fit.reason
        fits.append(fit.lambda_plus_per_m)
    assert fits[0] == pytest.approx(LAMBDA_PER_M, rel=1e-9)
    assert fits[1] == pytest.approx(LAMBDA_PER_M, rel=1e-9)


# ============================================================================ noses

W_M, MASS_NOSE_KG, TAIL_M = 0.0965, 0.219, 0.05
B0 = PAPER_B0_KG_M2
TIP = TipLaw()
#: The ellipse outline has at least 256 chords, uniform in the parametric angle: an
#: inscribed polygon's nose area falls short by 1 - sin(x)/x <= x^2 / 6, x = pi / 256.
ELLIPSE_CHORD_REL = (math.pi / 256) ** 2 / 6


def _with_tail(intruder_kwargs) -> IntruderGeometry:
    """The intruder with a TAIL_M long tail (the area follows from the nose)."""
    it = Intruder(width_m=W_M, area_m2=1.0, mass_kg=MASS_NOSE_KG, **intruder_kwargs)
    area = nose_area_m2(it) + W_M * TAIL_M
    return IntruderGeometry(Intruder(width_m=W_M, area_m2=area, mass_kg=MASS_NOSE_KG,
                                     **intruder_kwargs))


def _composite(nose_area, nose_sz, nose_ixx, nose_izz):
    """Area, junction->COM depth and I_mom of a nose (given its area, first moment in z
    and second moments about the junction) on a TAIL_M x W_M rectangle."""
    at, szt = W_M * TAIL_M, -W_M * TAIL_M ** 2 / 2
    ixt, izt = W_M ** 3 * TAIL_M / 12, W_M * TAIL_M ** 3 / 3
    area = nose_area + at
    zc = (nose_sz + szt) / area
    polar = nose_ixx + nose_izz + ixt + izt
    return area, zc, MASS_NOSE_KG / area * (polar - area * zc * zc)


def _triangle_closed(s):
    """Sharp triangle: apex at depth h = s W / 2, width W (1 - z / h) at depth z."""
    h = s * W_M / 2
    area = W_M * h / 2
    return _composite(area, area * h / 3, W_M ** 3 * h / 48, W_M * h ** 3 / 12)


def _ellipse_closed(length):
    """Half ellipse of semi-axes b = W / 2 (across) and L (down)."""
    b = W_M / 2
    return _composite(math.pi * b * length / 2, 2 * b * length ** 2 / 3,
                      math.pi * b ** 3 * length / 8, math.pi * b * length ** 3 / 8)


def _j1_triangle(s, z_cm):
    """J1 of the sharp sides: 2 int n_x n_z (r_z n_x - r_x n_z) dl (the derivative of
    cos^2(phi) (r x n) at zero tilt), with n = (+-s, 1) / sqrt(1 + s^2) and the side's
    midpoint at (+-W/4, s W/4 - z_cm): W s (2 s (s W / 4 - z_cm) - W / 2) / (1 + s^2)."""
    return W_M * s * (2 * s * (s * W_M / 4 - z_cm) - W_M / 2) / (1 + s * s)


def _j1_ellipse(length, z_cm):
    """The same integral over the exact half ellipse (adaptive quadrature)."""
    b = W_M / 2

    def integrand(t):
        tx, tz = b * math.sin(t), length * math.cos(t)
        dl = math.hypot(tx, tz)
        nx, nz = -tz / dl, tx / dl
        rx, rz = -b * math.cos(t), length * math.sin(t) - z_cm
        return 2 * nx * nz * (rz * nx - rx * nz) * dl

    turn = math.atan(length / b)         # where the normal turns (flat: near the junction)
    pts = sorted({min(turn, math.pi / 2 - 1e-9), math.pi / 2,
                  max(math.pi - turn, math.pi / 2 + 1e-9)})
    val, err = quad(integrand, 0.0, math.pi, points=pts, limit=2000, epsabs=0.0, epsrel=1e-12)
    assert err <= 1e-9 * abs(val)
    return val


def _check_roots(row, mass):
    lp, lm = row["lambda_plus_per_m"], row["lambda_minus_per_m"]
    beta, gamma = row["h0_model_kg_m"] / mass, row["gamma_per_m2"]
    assert lp >= lm
    assert lp + lm == pytest.approx(beta, rel=1e-12)
    assert lp * lm == pytest.approx(-gamma, rel=1e-12)
    assert row["stable"] == (gamma <= 0)


@pytest.mark.parametrize("s", [1e-6, 50.0])
def test_very_flat_and_very_long_triangles(s):
    g = _with_tail(dict(shape="triangle", slope=s, tip_radius_m=0.0))
    area, zc, i_mom = _triangle_closed(s)
    length_scale = s * W_M / 2 + TAIL_M
    assert g.polygon_area_m2 == pytest.approx(area, rel=1e-12)
    assert g.z_cm_m == pytest.approx(zc, rel=1e-12, abs=1e-13 * length_scale)
    assert g.moment_of_inertia_kg_m2 == pytest.approx(i_mom, rel=1e-12)
    assert shape_factor(g) == pytest.approx(shape_factor_triangle(W_M, s), rel=1e-12)
    row = predict(g)
    assert all(np.isfinite(v) for k, v in row.items() if isinstance(v, float))
    j1 = _j1_triangle(s, g.z_cm_m)
    # s = 1e-6: J1 = -W^2 s / 2 is 1e-6 of the side torques it is the difference of
    assert row["J1_m2"] == pytest.approx(j1, rel=1e-5 if s < 1e-3 else 1e-9)
    assert row["I_m"] == pytest.approx(W_M / (1 + s * s), rel=1e-15)
    h_tip = TIP.h_tip_kg_m(s)
    assert row["h0_model_kg_m"] == pytest.approx(B0 * W_M / (1 + s * s) + h_tip, rel=1e-14)
    lever = s * W_M / 2 - g.z_cm_m          # the sharp apex's depth below the COM
    gamma = (B0 * j1 + h_tip * lever) / i_mom
    assert row["gamma_per_m2"] == pytest.approx(gamma, rel=1e-5 if s < 1e-3 else 1e-9)
    assert row["gamma_no_tip_per_m2"] == pytest.approx(B0 * j1 / i_mom,
                                                       rel=1e-5 if s < 1e-3 else 1e-9)
    _check_roots(row, g.mass_kg)
    assert row["stable"] == (s < 1.0)


@pytest.mark.parametrize("s", [1e-6, 50.0])
def test_very_flat_and_very_long_rounded_triangles(s):
    """The paper's 1.5 mm tip on both: the drawn arc has TIP_ARC_SEGMENTS chords."""
    r = 0.0015
    g = _with_tail(dict(shape="triangle", slope=s, tip_radius_m=r))
    dpsi = 2 * math.atan(s) / TIP_ARC_SEGMENTS
    chord_loss = TIP_ARC_SEGMENTS * r * r / 2 * (dpsi - math.sin(dpsi))
    assert g.polygon_area_m2 == pytest.approx(g.area_m2 - chord_loss, rel=1e-12)
    row = predict(g)
    assert all(np.isfinite(v) for k, v in row.items() if isinstance(v, float))
    # the collision surface keeps the sharp sides; the tip force acts at the real tip
    j1 = _j1_triangle(s, g.z_cm_m)
    assert row["J1_m2"] == pytest.approx(j1, rel=1e-5 if s < 1e-3 else 1e-9)
    tip_depth = s * W_M / 2 - r * (math.sqrt(1 + s * s) - 1) - g.z_cm_m
    assert g.tip_body[1] == pytest.approx(tip_depth, rel=1e-12)
    gamma = (B0 * j1 + TIP.h_tip_kg_m(s) * tip_depth) / g.moment_of_inertia_kg_m2
    assert row["gamma_per_m2"] == pytest.approx(gamma, rel=1e-5 if s < 1e-3 else 1e-9)
    _check_roots(row, g.mass_kg)


@pytest.mark.parametrize("ratio", [1e-6, 1e-3, 1.0, 30.0, 1e3])
def test_very_flat_and_very_long_ellipses(ratio):
    length = ratio * W_M
    g = _with_tail(dict(shape="ellipse", nose_length_m=length))
    area, zc, i_mom = _ellipse_closed(length)
    nose = math.pi * W_M / 2 * length / 2
    assert abs(g.polygon_area_m2 - area) <= ELLIPSE_CHORD_REL * nose
    assert abs(g.z_cm_m - zc) <= 2 * ELLIPSE_CHORD_REL * (length + TAIL_M)
    assert g.moment_of_inertia_kg_m2 == pytest.approx(i_mom, rel=2 * ELLIPSE_CHORD_REL)
    closed = shape_factor_ellipse(W_M / 2, length)
    assert np.isfinite(closed) and 0 < closed <= W_M
    assert shape_factor(g) == pytest.approx(closed, rel=2e-5)
    row = predict(g)
    assert all(np.isfinite(v) for k, v in row.items() if isinstance(v, float))
    assert row["I_m"] == closed
    assert row["h0_model_kg_m"] == pytest.approx(B0 * closed, rel=1e-15)
    j1 = _j1_ellipse(length, g.z_cm_m)
    if ratio >= 3:
        # long noses: the polygon is fine (chords far below the curvature radius), so J1
        # must be exact to its discretisation, whatever the nose's aspect
        assert row["J1_m2"] == pytest.approx(j1, rel=5e-6)
    else:
        # flat noses: the torque comes from the turn of the normal at the junction, which
        # the >= 256 chords resolve to ~1e-5 of the natural torque scale
        lead = g.surface(0.0)
        scale = float(np.hypot(*lead.midpoints.T).max() * lead.lengths_m.sum())
        assert abs(row["J1_m2"] - j1) <= 2e-5 * scale
    assert row["gamma_per_m2"] == pytest.approx(B0 * row["J1_m2"] / i_mom,
                                                rel=4 * ELLIPSE_CHORD_REL)
    _check_roots(row, g.mass_kg)
    assert row["stable"] == (j1 < 0)


@pytest.mark.parametrize("scale", [1e-9, 1.0, 1e3])
def test_outlier_rejection_is_scale_free(scale):
    """The depth-outlier passes (``differentiate(..., outlier_bound=)``) on a decelerating
    series with a ten-sample glitch find the same samples, and give the same
    derivatives to rounding, whatever the unit of the series."""
    fps = 40000.0
    t = (np.arange(4000) - 1000) / fps
    rng = np.random.default_rng(5)
    y = np.where(t < 0, 3.0 * t + 4.9 * t ** 2, 3.0 * t - 40.0 * t ** 2)
    y = y + rng.normal(0.0, 1e-5, len(t))
    y[1020:1030] += 3e-4                       # 30 noise sigmas, ten samples
    out = {}
    for s in (1.0, scale):
        _, v, a, info = differentiate(t, s * y, fps, breaks=[1000.0], outlier_bound=s * 5e-5,
                                      return_info=True)
        out[s] = (v / s, a / s, info["outliers"])
    np.testing.assert_array_equal(out[scale][2], out[1.0][2])
    assert np.flatnonzero(out[1.0][2]).tolist() == list(range(1020, 1030))
    assert np.all(np.isfinite(out[scale][0]))
    np.testing.assert_allclose(out[scale][0], out[1.0][0], rtol=0, atol=1e-6)
    np.testing.assert_allclose(out[scale][1], out[1.0][1], rtol=0, atol=1e-2)
    assert np.abs(out[1.0][0][1000:1100] - (3.0 - 80.0 * t[1000:1100])).max() < 0.01

"""Low-pass differentiation against an exact impact trajectory (issue 4 targets).

The trajectory is integrated here with scipy: free fall, then the force law
m a = m g - k z - h v^2 from impact to rest, then rest; the pose noise is the
issue's 0.05-0.1 px at 0.5 mm/px, sampled at 40 kHz.
"""

import math

import numpy as np
import pytest
from scipy.integrate import solve_ivp

from photoimpact.kinematics import (BUTTER_ORDER, DEFAULT_ACCEL_NOISE_FRACTION,
                                    default_cutoff_hz, derivative_noise, differentiate,
                                    estimate_noise)

FPS = 40000.0
M_PER_PX = 5.0e-4
MASS_KG, G, H_KG_M, K_N_M, V0 = 0.219, 9.81, 0.5, 1000.0, 3.5
N_PRE, N_POST = 200, 400
IMPACT_OFFSET = 0.37      # impact between frames


def exact_impact(v0, h_of_z, k_N_m, *, fps, n_pre, n_post, impact_offset, mass_kg=MASS_KG,
                 g=G, rtol=1e-11, atol=1e-13) -> dict:
    """Exact z, v, a of an impact with rest: free fall, then ``m a = m g - k z - h(z) v^2``
    from impact to rest (scipy), then rest; sampled at ``fps`` with the impact
    ``impact_offset`` of a frame after frame ``n_pre``. Also returns ``t_stop``,
    ``i_imp``, ``i_stop``, ``breaks`` (both) and ``a_peak``."""
    def rhs(t, s):
        return [s[1], g - (k_N_m * s[0] + h_of_z(s[0]) * s[1] ** 2) / mass_kg]

    def stopped(t, s):
        return s[1]
    stopped.terminal, stopped.direction = True, -1
    sol = solve_ivp(rhs, [0, 1], [0, v0], events=stopped, rtol=rtol, atol=atol,
                    dense_output=True)
    t_stop = sol.t_events[0][0]
    z_stop = sol.y_events[0][0][0]
    i_imp = n_pre + impact_offset
    n = int(n_pre + t_stop * fps) + n_post
    t = (np.arange(n) - i_imp) / fps
    z, v, a = np.empty(n), np.empty(n), np.empty(n)
    pre, mid, post = t < 0, (t >= 0) & (t < t_stop), t >= t_stop
    z[pre], v[pre], a[pre] = v0 * t[pre] + 0.5 * g * t[pre] ** 2, v0 + g * t[pre], g
    zz = sol.sol(t[mid])
    z[mid], v[mid] = zz
    a[mid] = g - (k_N_m * zz[0] + h_of_z(zz[0]) * zz[1] ** 2) / mass_kg
    z[post], v[post], a[post] = z_stop, 0.0, 0.0
    i_stop = i_imp + t_stop * fps
    return dict(t=t, z=z, v=v, a=a, t_stop=t_stop, i_imp=i_imp, i_stop=i_stop,
                breaks=[i_imp, i_stop], a_peak=float(np.abs(a[mid]).max()))


@pytest.fixture(scope="module")
def impact():
    """Exact z, v, a of an impact with rest, sampled at 40 kHz."""
    return exact_impact(V0, lambda z: H_KG_M, K_N_M, fps=FPS, n_pre=N_PRE, n_post=N_POST,
                        impact_offset=IMPACT_OFFSET)


@pytest.mark.parametrize("noise_px", [0.05, 0.1])
def test_issue_targets_on_exact_trajectory(impact, noise_px):
    """v0 <= 0.5 %, vz RMS <= 1 % of v0, az RMS <= 5 % of the peak away from 2 ms."""
    rng = np.random.default_rng(int(noise_px * 100))
    t, i_imp = impact["t"], impact["i_imp"]
    k0 = int(math.floor(i_imp))
    frac = i_imp - k0
    inner = (t > 0.002) & (t < impact["t_stop"] - 0.002)
    moving = (t >= 0) & (t < impact["t_stop"])
    v0_err, vz_rms, az_rms = [], [], []
    for _ in range(8):
        z = impact["z"] + rng.normal(0.0, noise_px * M_PER_PX, len(t))
        _, vz, az = differentiate(t, z, FPS, breaks=[i_imp, impact["i_stop"]])
        v0 = (1 - frac) * vz[k0] + frac * vz[k0 + 1]     # as process interpolates it
        v0_err.append(abs(v0 - V0) / V0)
        vz_rms.append(np.sqrt(np.mean((vz[moving] - impact["v"][moving]) ** 2)) / V0)
        az_rms.append(np.sqrt(np.mean((az[inner] - impact["a"][inner]) ** 2))
                      / impact["a_peak"])
    assert np.mean(v0_err) < 0.0025 and max(v0_err) < 0.005
    assert max(vz_rms) < 0.01
    assert max(az_rms) < 0.05


def test_rest_is_rest_and_free_fall_is_g(impact):
    """Away from the breaks, the ends are neither rung nor pulled to zero."""
    rng = np.random.default_rng(3)
    t = impact["t"]
    z = impact["z"] + rng.normal(0.0, 0.05 * M_PER_PX, len(t))
    zs, vz, az = differentiate(t, z, FPS, breaks=[impact["i_imp"], impact["i_stop"]])
    rest = t > impact["t_stop"] + 0.002
    fall = t < -0.001
    assert np.abs(vz[rest]).max() < 0.01 * V0
    assert abs(np.median(az[fall]) - G) < 0.4 * G     # 5 ms of 0.05 px noise: +-3 m/s^2
    assert np.abs(zs[rest] - impact["z"][rest]).max() < 0.05 * M_PER_PX


def test_breaks_beat_plain_filtering_at_the_impact(impact):
    """Without the breaks the filter smears the jump of a; with them it does not."""
    t = impact["t"]
    z = impact["z"]
    window = (t > 0.0005) & (t < 0.002)
    _, _, a_plain = differentiate(t, z, FPS, cutoff_hz=250.0)
    _, _, a_knot = differentiate(t, z, FPS, cutoff_hz=250.0,
                                 breaks=[impact["i_imp"], impact["i_stop"]])
    err_plain = np.abs(a_plain[window] - impact["a"][window]).max()
    err_knot = np.abs(a_knot[window] - impact["a"][window]).max()
    assert err_knot < 0.5 * err_plain


def test_known_free_fall_sharpens_the_entry_deceleration():
    """A flat nose's entry: the deceleration jumps to ~36 m/s^2 at impact and relaxes
    within a few mm, after only 100 frames (2.5 ms) of free fall, with the tracker's
    0.01 px of noise. Told that the acceleration before the impact is g, the knot fits
    only the shared value and slope on that side and picks the entry's window by the
    deceleration: over the first 2 ms the error falls from 3.8 to 2.4 m/s^2 RMS (mean
    of 8 noise draws); the impact speed stays within 0.25 %."""
    v0 = 3.0
    imp = exact_impact(v0, lambda z: 0.45 * (1.0 + 1.5 * np.exp(-np.asarray(z) / 0.003)),
                       150.0, fps=FPS, n_pre=100, n_post=400, impact_offset=IMPACT_OFFSET)
    t = imp["t"]
    entry = (t > 0) & (t < 0.002)
    k0 = int(math.floor(imp["i_imp"]))
    frac = imp["i_imp"] - k0
    err = {None: [], G: []}
    for seed in range(8):
        z = imp["z"] + np.random.default_rng(seed).normal(0.0, 0.01 * M_PER_PX, len(t))
        for known in err:
            _, vz, az = differentiate(t, z, FPS, breaks=imp["breaks"], local_cutoff=True,
                                      first_break_accel=known)
            err[known].append(np.sqrt(np.mean((az[entry] - imp["a"][entry]) ** 2)))
            if known is not None:
                v_imp = (1 - frac) * vz[k0] + frac * vz[k0 + 1]
                assert abs(v_imp / v0 - 1.0) < 0.0025
    assert np.mean(err[G]) < 3.0                        # of ~36 m/s^2 there
    assert np.mean(err[G]) < 0.7 * np.mean(err[None])


def test_known_free_fall_needs_a_knot_at_the_first_break(impact):
    """The known acceleration goes to the knot at the first break only: a series that
    starts after the impact (its first break before sample 0), or one with a gap just
    before the impact (no knot there), comes out exactly as without it."""
    rng = np.random.default_rng(5)
    t, i_imp, i_stop = impact["t"], impact["i_imp"], impact["i_stop"]
    z = impact["z"] + rng.normal(0.0, 0.02 * M_PER_PX, len(t))
    k0 = int(math.ceil(i_imp))
    late = z[k0 + 40:]
    shifted = [i_imp - (k0 + 40), i_stop - (k0 + 40)]
    gap = z.copy()
    gap[k0 - 5:k0] = np.nan
    for series, t_s, breaks in ((late, t[k0 + 40:], shifted), (gap, t, impact["breaks"])):
        plain = differentiate(t_s, series, FPS, breaks=breaks, local_cutoff=True)
        known = differentiate(t_s, series, FPS, breaks=breaks, local_cutoff=True,
                              first_break_accel=G)
        for a, b in zip(plain, known):
            assert np.array_equal(a, b, equal_nan=True)


def test_a_glitch_after_the_impact_is_left_out(impact):
    """A depth misread by up to 0.75 px for ten frames, 10-19 frames after the impact
    (a flat bottom 1.5-3 px into the bed on the paper's camera, where all its probes
    read the loaded grains under it alike): the knot fit at the impact leans on it
    (vz at impact off by several %), unless the samples beyond ``outlier_bound`` are
    left out. Those are found, and a series without outliers is untouched."""
    rng = np.random.default_rng(11)
    t, i_imp, breaks = impact["t"], impact["i_imp"], [impact["i_imp"], impact["i_stop"]]
    z = impact["z"] + rng.normal(0.0, 0.02 * M_PER_PX, len(t))
    k0 = int(math.ceil(i_imp))
    bump = np.zeros(len(t))
    bump[k0 + 10:k0 + 20] = np.array([0.2, 0.3, 0.75, 0.7, 0.6, 0.4, 0.1, 0.3, 0.2, 0.1])
    zg = z + bump * M_PER_PX
    bound = 0.1 * M_PER_PX
    near = (t >= 0) & (t < 0.004)

    def vz_err(vz):
        return np.abs(vz[near] - impact["v"][near]).max() / V0

    _, vz_clean, az_clean = differentiate(t, z, FPS, breaks=breaks)
    _, vz_plain, _ = differentiate(t, zg, FPS, breaks=breaks)
    _, vz_rob, az_rob, info = differentiate(t, zg, FPS, breaks=breaks, outlier_bound=bound,
                                            return_info=True)
    assert vz_err(vz_plain) > 0.02                        # the glitch does bend it
    assert vz_err(vz_rob) < max(2.0 * vz_err(vz_clean), 0.002)
    big = bump > 0.15
    assert info["outliers"][big].all()                  # every sample beyond 0.15 px ...
    assert info["outliers"].sum() <= big.sum() + 2      # ... and hardly any other
    # without outliers the output is the plain one, bit for bit
    _, vz_same, az_same, info0 = differentiate(t, z, FPS, breaks=breaks, outlier_bound=bound,
                                               return_info=True)
    assert not info0["outliers"].any()
    np.testing.assert_array_equal(vz_same, vz_clean)
    np.testing.assert_array_equal(az_same, az_clean)
    with pytest.raises(ValueError, match="outlier_bound"):
        differentiate(t, z, FPS, breaks=breaks, outlier_bound=0.0)


def test_polynomials_are_exact():
    """A quadratic passes unchanged: the filter and the end extensions are exact on it."""
    t = np.arange(3000) / FPS
    z = 0.01 + 3.0 * t - 20.0 * t ** 2
    zs, v, a = differentiate(t, z, FPS, cutoff_hz=300.0)
    assert np.allclose(zs, z, atol=1e-9)
    assert np.allclose(v, 3.0 - 40.0 * t, atol=1e-5)      # 3 ppm of the speed
    assert np.allclose(a, -40.0, atol=0.01)


def test_nan_gaps_are_kept_and_pieces_handled():
    t = np.arange(2000) / FPS
    y = 2.0 * t
    y[500:520] = np.nan
    y[1995] = np.nan
    ys, v, a = differentiate(t, y, FPS, cutoff_hz=400.0)
    assert np.isnan(ys[500:520]).all() and np.isnan(v[1995])
    ok = np.isfinite(y)
    ok[1996:] = False           # a 4-sample piece: fitted, still finite
    assert np.allclose(v[ok], 2.0, atol=2e-4)
    ys1, v1, a1 = differentiate(t[:1], y[:1], FPS)
    assert np.isnan(v1[0]) and ys1[0] == y[0]


def test_noise_estimate_and_default_cutoff():
    rng = np.random.default_rng(1)
    t = np.arange(20000) / FPS
    y = 0.05 * np.sin(2 * np.pi * 20 * t)
    for sigma in (1e-6, 1e-4):
        est = estimate_noise(y + rng.normal(0, sigma, len(t)))
        assert est == pytest.approx(sigma, rel=0.05)
    # the documented rule: the noise part of a is the set fraction of the scale
    fc = default_cutoff_hz(FPS, 5e-5, 200.0)
    assert derivative_noise(5e-5, fc, FPS, 2, BUTTER_ORDER) == pytest.approx(
        DEFAULT_ACCEL_NOISE_FRACTION * 200.0, rel=1e-6)
    assert 100.0 < fc < 400.0
    # measured: the noise of the second derivative of pure noise matches the formula
    noise = rng.normal(0, 1e-4, 40000)
    _, _, a = differentiate(np.arange(40000) / FPS, noise, FPS, cutoff_hz=300.0)
    pred = derivative_noise(1e-4, 300.0, FPS, 2)
    assert np.std(a[2000:-2000]) == pytest.approx(pred, rel=0.1)


def test_uneven_time_stamps_are_rejected():
    t = np.arange(100) / FPS
    t[50] += 0.5 / FPS
    with pytest.raises(ValueError):
        differentiate(t, np.zeros(100), FPS)


N_STRESS = 1_000_000


@pytest.fixture(scope="module")
def series():
    """A million samples (25 s at 40 kHz) of a smooth motion."""
    t = np.arange(N_STRESS) / FPS
    return t, 0.3 * np.sin(2 * np.pi * 5 * t) + 0.01 * t


class TestStress:
    """Issue 6: a million samples, noise from 1e-9 to 1e3, float32 input."""

    N = N_STRESS

    @pytest.mark.parametrize("sigma", [1e-9, 1e3])
    def test_extreme_noise_stays_finite(self, series, sigma):
        t, y = series
        rng = np.random.default_rng(7)
        ys, v, a, info = differentiate(t, y + rng.normal(0, sigma, self.N), FPS,
                                       return_info=True)
        assert np.isfinite(ys).all() and np.isfinite(v).all() and np.isfinite(a).all()
        assert info["noise"] == pytest.approx(sigma, rel=0.05)
        v_true = 0.3 * 2 * np.pi * 5 * np.cos(2 * np.pi * 5 * t) + 0.01
        if sigma < 1e-6:
            # the cutoff goes to its highest allowed value and the result is exact
            assert info["cutoff_hz"] == pytest.approx(0.1 * FPS)
            assert np.sqrt(np.mean((v - v_true) ** 2)) < 1e-4
        else:
            # the cutoff goes to its floor; the noise is beaten down by the filter
            assert info["cutoff_hz"] < 20.0
            assert np.std(v) < 0.01 * sigma * FPS

    def test_float32_matches_float64(self, series):
        t, y = series
        rng = np.random.default_rng(8)
        y = (y + rng.normal(0, 1e-4, self.N))[:200000]
        t = t[:200000]
        _, v64, _ = differentiate(t, y, FPS, cutoff_hz=200.0)
        _, v32, _ = differentiate(t.astype(np.float32), y.astype(np.float32), FPS,
                                  cutoff_hz=200.0)
        assert np.abs(v32 - v64).max() < 1e-3 * np.abs(v64).max()


def test_red_noise_lowers_the_default_cutoff():
    """Correlated (red) position noise, as the pose's, is measured where the filter's
    edge is: the acceleration error stays at the target fraction of its scale."""
    from scipy.signal import butter, sosfiltfilt
    from photoimpact.kinematics import differentiate, DEFAULT_ACCEL_NOISE_FRACTION
    fps, n = 40000.0, 4000
    t = np.arange(n) / fps
    a0 = -60.0                                   # m/s^2, constant deceleration
    z = 3.5 * t + 0.5 * a0 * t ** 2
    rng = np.random.default_rng(5)
    white = rng.normal(0, 1, n)
    sos = butter(2, 1000.0, fs=fps, output="sos")  # noise correlated below 1 kHz
    red = sosfiltfilt(sos, white)
    noise = 5e-6 * red / red.std() + 1e-6 * rng.normal(0, 1, n)
    _, _, a, info = differentiate(t, z + noise, fps, return_info=True)
    inner = slice(200, n - 200)
    err = np.sqrt(np.mean((a[inner] - a0) ** 2))
    # the white (third-difference) estimate alone would give ~3x this error
    assert err < 2.5 * DEFAULT_ACCEL_NOISE_FRACTION * abs(a0)


@pytest.mark.parametrize("v0_m_s", [5.0, 6.0])
def test_a_nose_entering_is_not_taken_for_noise(v0_m_s):
    """A pointed nose's drag grows while it enters (h ~ z up to the nose length): at
    20 kHz the band noise measured against a 25 Hz smoothing read that motion as noise
    (30-49x the true white noise, cutoff ~70-85 Hz). The pilot is a frequency of the
    motion, not a fraction of the frame rate: the noise is read within 15 % and the
    cutoff is the one the true noise gives, within 15 %."""
    fps, nose_m, sigma_m = 20000.0, 0.0965, 0.005 * 7.5e-4
    imp = exact_impact(v0_m_s, lambda z: 0.34 * np.minimum(1.0, np.maximum(z, 0.0) / nose_m),
                       100.0, fps=fps, n_pre=100, n_post=200, impact_offset=IMPACT_OFFSET)
    z = imp["z"] + np.random.default_rng(3).normal(0.0, sigma_m, len(imp["t"]))
    _, _, _, info = differentiate(imp["t"], z, fps, breaks=imp["breaks"], return_info=True)
    assert info["noise"] == pytest.approx(sigma_m, rel=0.15)
    want = default_cutoff_hz(fps, sigma_m, imp["a_peak"])
    assert info["cutoff_hz"] == pytest.approx(want, rel=0.15)


@pytest.mark.parametrize("cutoff_hz", [50.0, 137.25, 200.0])
def test_filter_passes_are_scipys_bit_for_bit(cutoff_hz):
    """The compiled zero-phase filter gives ``scipy.signal.sosfiltfilt``'s samples exactly,
    and the cached pilot design is the one scipy makes."""
    from scipy.signal import butter, sosfiltfilt
    from photoimpact import kinematics as kin
    fps = 40000.0
    y = np.cumsum(np.random.default_rng(7).normal(size=1500)) * 1e-4
    f = kin._filter(kin.BUTTER_ORDER, cutoff_hz, fps)
    assert np.array_equal(f.sos, butter(kin.BUTTER_ORDER, cutoff_hz, fs=fps, output="sos"))
    out = np.empty(len(y))
    kin._filtfilt(f.sos, f.zi, f.edge, y, out)
    assert np.array_equal(out, sosfiltfilt(f.sos, y))


def test_compiled_trend_and_gradient_are_numpys_bit_for_bit():
    """The smoothing's cubic trend and derivatives give numpy's values exactly."""
    from photoimpact import kinematics as kin
    rng = np.random.default_rng(11)
    f = np.cumsum(rng.normal(size=2001))
    y0, y1, g0, g1 = rng.normal(size=4)
    u = np.arange(len(f)) / (len(f) - 1.0)
    want = ((2 * u - 3) * u * u + 1) * y0 + (u - 1) ** 2 * u * g0 \
        + (3 - 2 * u) * u * u * y1 + (u - 1) * u * u * g1
    got = np.empty(len(f))
    kin._cubic_trend(y0, y1, g0, g1, got)
    assert np.array_equal(got, want)
    kin._gradient(f, 2.5e-5, got)
    assert np.array_equal(got, np.gradient(f, 2.5e-5))

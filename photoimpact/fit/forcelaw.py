"""The force law ``m a = m g - f(z) - h(z) v^2`` measured bin by bin in depth.

At each depth bin every trajectory of a group gives one point: the bin means of
``v^2`` and of ``m (g - a)`` over its samples in the bin (SPEC sign: ``a = az``
is negative while decelerating, so ``m (g - a) = f + h v^2``). Across the
trajectories, a straight line ``m (g - a) = f(z) + h(z) v^2`` gives the intercept
``f(z)`` and the slope ``h(z)`` with their standard errors (Clark et al.,
Sec. III C and Ref. [Clark2013]). ``h0`` is the plateau of ``h(z)`` once the
nose is submerged.

The regression is done on the *centred* regressor ``v^2 - mean(v^2)`` with a
least-squares solver (:func:`numpy.linalg.lstsq`, SVD based), so that nearly
collinear speeds (all ``v^2`` close to one large value) lose no precision to
the cancellation that the normal equations ``[1, v^2]^T [1, v^2]`` would suffer.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

#: Default depth-bin width [m]: one grain diameter (5.2 mm mean, Clark et al. Sec. III A)
#: so that each bin averages over the force fluctuations of about one grain layer.
DEFAULT_BIN_WIDTH_M = 0.005
#: Fewest trajectories in a bin for a fit: two parameters plus one degree of freedom
#: left for the standard errors.
DEFAULT_MIN_TRAJECTORIES = 3
#: Smallest range of the trajectories' bin-mean v^2 [m^2/s^2] for a slope: 0.25 m^2/s^2
#: is 0.04 m/s of spread at 3 m/s, ten times the speed noise of the pose tracking at
#: 40 kHz and 0.5 mm/px (0.1 px over a 1 ms low-pass window); below it the trajectories
#: are, to measurement precision, the same trajectory and h cannot be separated from f.
DEFAULT_MIN_V2_RANGE_M2_S2 = 0.25
#: A trajectory takes part in a bin when its samples cover at least this fraction of it
#: (a trajectory stopping inside the bin would otherwise shift the bin's depth).
DEFAULT_MIN_BIN_COVERAGE = 0.5
#: h0 is the plateau of h(z) beyond the nose's submersion depth plus at least this many
#: grain diameters: the transient of h(z) ends "roughly at the time at which the nose
#: penetrates" and the velocity field around it has formed (Clark et al. Sec. IV A).
DEFAULT_H0_MARGIN_GRAINS = 2.0
#: The plateau's start is then moved deeper while the window of this many bins that
#: starts there has a common h that differs from that of all the bins deeper than it ...
DEFAULT_PLATEAU_WINDOW_BINS = 3
#: ... by more than this many combined standard errors (1.5: a window that disagrees
#: by chance only delays the start by one bin, and a transient must be small to pass) ...
DEFAULT_PLATEAU_N_SIGMA = 1.5
#: ... and by more than this fraction (a 1 % transient left in is harmless).
DEFAULT_PLATEAU_REL_TOL = 0.01
#: A blunt nose's impact transient (:func:`entry_overshoot`) stands above h0 by more than
#: this fraction while the nose enters. On the paper-scale study the blunt noses' h(z)
#: peaks 26 % (s = 0.5), 43 % (the flat ellipse) and 87 % (s = 0) above h0; a pointed
#: nose's h(z), rising onto h0, wanders up to 4 % above it where its junction enters
#: (s = 2 at z = 10.25 cm), several standard errors but no transient.
DEFAULT_ENTRY_OVERSHOOT_REL = 0.10


@dataclass
class TrajectorySamples:
    """Samples of one trajectory between impact and stop.

    Attributes
    ----------
    z_m, vz_m_s, az_m_s2 : ndarray
        Depth [m], downward speed [m/s] and acceleration [m/s^2] (SPEC signs).
    """

    z_m: np.ndarray
    vz_m_s: np.ndarray
    az_m_s2: np.ndarray


@dataclass
class ForceLaw:
    """Measured f(z), h(z) and h0 of one intruder.

    Attributes
    ----------
    z_m : ndarray
        Mean depth of the samples used in each kept bin [m].
    f_N, h_kg_m : ndarray
        Static term f(z) [N] and velocity-squared coefficient h(z) [kg/m].
    f_err_N, h_err_kg_m : ndarray
        Their standard errors.
    n : ndarray of int
        Number of trajectories in each bin.
    n_bins_few : int
        Bins left out for having fewer than ``min_trajectories`` trajectories.
    n_bins_no_spread : int
        Bins left out for too small a spread of v^2 across trajectories.
    h0_kg_m, h0_err_kg_m : float
        Plateau of h(z) beyond ``z_plateau_m`` (the slope common to the plateau's
        bins) and its standard error (NaN when no bin qualifies).
    h0_n_bins : int
        Bins in the plateau.
    messages : list of str
        What was left out and why.
    """

    z_m: np.ndarray
    f_N: np.ndarray
    h_kg_m: np.ndarray
    f_err_N: np.ndarray
    h_err_kg_m: np.ndarray
    n: np.ndarray
    n_bins_few: int = 0
    n_bins_no_spread: int = 0
    h0_kg_m: float = math.nan
    h0_err_kg_m: float = math.nan
    h0_n_bins: int = 0
    z_plateau_m: float = math.nan
    messages: list = field(default_factory=list)

    def f_of_z(self, z_m) -> np.ndarray:
        """f at depths ``z_m`` [N], linear between bins, the end values beyond them.

        Returns NaN everywhere when no bin was fitted.
        """
        z_m = np.asarray(z_m, float)
        ok = np.isfinite(self.f_N)
        if not ok.any():
            return np.full_like(z_m, np.nan)
        return np.interp(z_m, self.z_m[ok], self.f_N[ok])


def linear_fit(x: np.ndarray, y: np.ndarray) -> tuple[float, float, float, float]:
    """Straight line ``y = a + b x`` by least squares on the centred regressor.

    Parameters
    ----------
    x, y : ndarray, shape (n,)
        ``n >= 2`` points; ``x`` must not be constant.

    Returns
    -------
    a, b, a_err, b_err : float
        Intercept at ``x = 0``, slope and their standard errors (NaN for ``n = 2``,
        which leaves no degree of freedom).

    Notes
    -----
    With ``xc = x - mean(x)`` the design matrix ``[1, xc]`` has orthogonal
    columns, so its condition number is ``sqrt(n) / |xc|`` rather than
    ``~ mean(x)^2 / var(x)``; the intercept at 0 follows as ``a = a_c - b mean(x)``
    and its variance as ``s^2 (1/n + mean(x)^2 / Sxx)``.
    """
    x = np.asarray(x, float)
    y = np.asarray(y, float)
    n = len(x)
    x_mean = float(np.mean(x))
    xc = x - x_mean
    design = np.stack([np.ones(n), xc], axis=1)
    coef, *_ = np.linalg.lstsq(design, y, rcond=None)
    a_c, b = float(coef[0]), float(coef[1])
    a = a_c - b * x_mean
    sxx = float(np.dot(xc, xc))
    if n > 2 and sxx > 0:
        resid = y - design @ coef
        s2 = float(np.dot(resid, resid)) / (n - 2)
        b_err = math.sqrt(s2 / sxx)
        a_err = math.sqrt(s2 * (1.0 / n + x_mean * x_mean / sxx))
    else:
        a_err = b_err = math.nan
    return a, b, a_err, b_err


def bin_means(samples: list[TrajectorySamples], mass_kg: float, gravity_m_s2: float,
              edges_m: np.ndarray, min_coverage: float = DEFAULT_MIN_BIN_COVERAGE
              ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Bin means of each trajectory: depth, v^2 and m (g - a).

    Parameters
    ----------
    samples : list of TrajectorySamples
    mass_kg, gravity_m_s2 : float
    edges_m : ndarray, shape (B + 1,)
        Bin edges [m].
    min_coverage : float
        Fraction of the bin width a trajectory's samples must span to take part.

    Returns
    -------
    z_mean, v2_mean, load_mean : ndarray, shape (T, B)
        NaN where a trajectory does not take part in a bin.
    count : ndarray of int, shape (T, B)
        Samples of each trajectory in each bin.
    """
    n_traj, n_bins = len(samples), len(edges_m) - 1
    z_mean = np.full((n_traj, n_bins), np.nan)
    v2_mean = np.full((n_traj, n_bins), np.nan)
    load_mean = np.full((n_traj, n_bins), np.nan)
    count = np.zeros((n_traj, n_bins), dtype=int)
    width = np.diff(edges_m)
    for i, s in enumerate(samples):
        ok = np.isfinite(s.z_m) & np.isfinite(s.vz_m_s) & np.isfinite(s.az_m_s2)
        z, v, a = s.z_m[ok], s.vz_m_s[ok], s.az_m_s2[ok]
        b = np.searchsorted(edges_m, z, side="right") - 1
        inside = (b >= 0) & (b < n_bins)
        b, z, v, a = b[inside], z[inside], v[inside], a[inside]
        if len(b) == 0:
            continue
        cnt = np.bincount(b, minlength=n_bins)
        sz = np.bincount(b, weights=z, minlength=n_bins)
        sv2 = np.bincount(b, weights=v * v, minlength=n_bins)
        sload = np.bincount(b, weights=mass_kg * (gravity_m_s2 - a), minlength=n_bins)
        zmin = np.full(n_bins, np.inf)
        zmax = np.full(n_bins, -np.inf)
        np.minimum.at(zmin, b, z)
        np.maximum.at(zmax, b, z)
        # the span of a bin's samples, counting half a sample spacing at each end
        spacing = np.where(cnt > 1, (zmax - zmin) / np.maximum(cnt - 1, 1), 0.0)
        span = np.where(cnt > 0, zmax - zmin + spacing, 0.0)
        use = (cnt > 0) & (span >= min_coverage * width)
        count[i] = cnt
        with np.errstate(invalid="ignore", divide="ignore"):
            z_mean[i, use] = sz[use] / cnt[use]
            v2_mean[i, use] = sv2[use] / cnt[use]
            load_mean[i, use] = sload[use] / cnt[use]
    return z_mean, v2_mean, load_mean, count


def fit_force_law(samples: list[TrajectorySamples], mass_kg: float, gravity_m_s2: float, *,
                  bin_width_m: float = DEFAULT_BIN_WIDTH_M,
                  min_trajectories: int = DEFAULT_MIN_TRAJECTORIES,
                  min_v2_range_m2_s2: float = DEFAULT_MIN_V2_RANGE_M2_S2,
                  min_coverage: float = DEFAULT_MIN_BIN_COVERAGE,
                  z_plateau_m: float = 0.0,
                  detect_plateau: bool = True) -> ForceLaw:
    """Measure f(z), h(z) and h0 from the trajectories of one intruder.

    Parameters
    ----------
    samples : list of TrajectorySamples
        Each trajectory between impact and stop.
    mass_kg : float
        Intruder mass m [kg].
    gravity_m_s2 : float
        g [m/s^2].
    bin_width_m : float
        Depth-bin width [m].
    min_trajectories : int
        Fewest trajectories in a bin (>= 2; 2 gives no standard errors).
    min_v2_range_m2_s2 : float
        Smallest range (max - min) of the trajectories' bin-mean v^2 [m^2/s^2].
    min_coverage : float
        See :func:`bin_means`.
    z_plateau_m : float
        h0 comes from the bins deeper than this [m] (usually the nose's submersion
        depth plus a margin).
    detect_plateau : bool
        Move the plateau's start deeper while h(z) still differs from its deep
        value (:func:`plateau_start`), so that an impact transient that outlasts
        the nose's entry does not bias h0.

    Returns
    -------
    ForceLaw

    Notes
    -----
    ``h0`` is the slope common to all plateau bins, each keeping its own f
    (:func:`common_slope`); its error comes from the pooled residuals. The bins
    share trajectories, whose fluctuations are correlated over about a collision
    time, so the error is a lower bound in that sense.
    """
    if bin_width_m <= 0:
        raise ValueError(f"bin_width_m must be > 0, got {bin_width_m}")
    if min_trajectories < 2:
        raise ValueError(f"min_trajectories must be >= 2, got {min_trajectories}")
    empty = np.empty(0)
    z_all = [s.z_m[np.isfinite(s.z_m)] for s in samples]
    z_all = [z for z in z_all if len(z)]
    if not z_all:
        law = ForceLaw(empty, empty, empty, empty, empty, np.empty(0, int),
                       z_plateau_m=z_plateau_m)
        law.messages.append("no samples between impact and stop")
        return law
    z_hi = max(float(np.max(z)) for z in z_all)
    n_bins = max(1, int(math.ceil(max(z_hi, 0.0) / bin_width_m)))
    edges = np.arange(n_bins + 1) * bin_width_m
    z_mean, v2_mean, load_mean, _ = bin_means(samples, mass_kg, gravity_m_s2, edges,
                                              min_coverage)
    rows = []
    kept: list[tuple[np.ndarray, np.ndarray]] = []
    n_few = n_spread = 0
    for b in range(n_bins):
        use = np.isfinite(v2_mean[:, b]) & np.isfinite(load_mean[:, b])
        n = int(use.sum())
        if n == 0:
            continue
        if n < min_trajectories:
            n_few += 1
            continue
        v2 = v2_mean[use, b]
        # identical v^2 give no slope whatever the threshold (the centred regressor
        # would be the rounding of their mean: h = 0 with a zero error)
        spread = float(np.ptp(v2))
        if spread < min_v2_range_m2_s2 or spread <= 0.0:
            n_spread += 1
            continue
        f, h, f_err, h_err = linear_fit(v2, load_mean[use, b])
        rows.append((float(np.mean(z_mean[use, b])), f, h, f_err, h_err, n))
        kept.append((v2, load_mean[use, b]))
    arr = np.array(rows, dtype=float).reshape(-1, 6)
    law = ForceLaw(z_m=arr[:, 0], f_N=arr[:, 1], h_kg_m=arr[:, 2], f_err_N=arr[:, 3],
                   h_err_kg_m=arr[:, 4], n=arr[:, 5].astype(int), n_bins_few=n_few,
                   n_bins_no_spread=n_spread, z_plateau_m=float(z_plateau_m))
    if n_few:
        law.messages.append(f"{n_few} depth bin(s) left out: fewer than {min_trajectories} "
                            "trajectories")
    if n_spread:
        law.messages.append(f"{n_spread} depth bin(s) left out: no spread of v^2 across the "
                            f"trajectories (range < {min_v2_range_m2_s2:g} m^2/s^2 or all "
                            "equal; give "
                            "trajectories of different impact speeds)")
    if len(law.z_m) == 0:
        law.messages.append("no depth bin could be fitted: f(z), h(z) and h0 are unknown")
        return law
    plateau = np.flatnonzero((law.z_m > z_plateau_m) & np.isfinite(law.h_kg_m))
    if detect_plateau and len(plateau):
        first = plateau_start([kept[i][0] for i in plateau], [kept[i][1] for i in plateau])
        if first > 0:
            law.messages.append(f"h(z) still in its transient beyond the nose's entry: the "
                                f"plateau starts at z = {law.z_m[plateau[first]]:.3g} m")
            # the plateau's start: half-way between the last transient bin and the first kept
            law.z_plateau_m = 0.5 * float(law.z_m[plateau[first - 1]] + law.z_m[plateau[first]])
        plateau = plateau[first:]
    h0, h0_err = common_slope([kept[i][0] for i in plateau], [kept[i][1] for i in plateau])
    n_plateau = len(plateau)
    law.h0_kg_m, law.h0_err_kg_m, law.h0_n_bins = h0, h0_err, n_plateau
    if n_plateau == 0:
        law.messages.append(f"no fitted bin deeper than {z_plateau_m:.4g} m (nose submerged): "
                            "h0 is unknown")
    return law


def entry_overshoot(law, z_entry_m: float, *, window_bins: int = DEFAULT_PLATEAU_WINDOW_BINS,
                    n_sigma: float = DEFAULT_PLATEAU_N_SIGMA,
                    rel_tol: float = DEFAULT_ENTRY_OVERSHOOT_REL) -> bool:
    """Whether h(z) stands above its plateau h0 while the nose enters.

    A blunt nose's impact transient: the drag starts above h0 and decays onto it
    (Clark et al. Sec. IV A). A pointed nose's h(z) instead rises onto h0 as its
    sides enter the bed, as the collisions of the submerged surface do. Windows of
    ``window_bins`` consecutive fitted bins starting shallower than ``z_entry_m``
    are averaged (weights 1/error^2); the transient is there when a window exceeds
    h0 by more than ``n_sigma`` combined standard errors (the plateau's,
    :func:`plateau_start`) and by more than ``rel_tol`` of h0
    (:data:`DEFAULT_ENTRY_OVERSHOOT_REL`). A transient spans several bins; one bin
    off by two standard errors is not one.

    Parameters
    ----------
    law : ForceLaw
        Fitted, with h0 (no h0: True, nothing is known of the transient).
    z_entry_m : float
        Windows start shallower than this (the nose's submersion depth plus the
        plateau's margin).
    window_bins : int
    n_sigma, rel_tol : float

    Returns
    -------
    bool
    """
    if not math.isfinite(law.h0_kg_m):
        return True
    ok = np.isfinite(np.asarray(law.h_kg_m, float))
    z = np.asarray(law.z_m, float)[ok]
    h = np.asarray(law.h_kg_m, float)[ok]
    err = np.asarray(law.h_err_kg_m, float)[ok]
    h0_err = law.h0_err_kg_m if math.isfinite(law.h0_err_kg_m) else 0.0
    for j in np.flatnonzero(z < z_entry_m):
        hw, ew = h[j:j + window_bins], err[j:j + window_bins]
        if np.all(np.isfinite(ew)) and np.all(ew > 0):
            w = 1.0 / ew ** 2
            mean, mean_err = float(np.dot(w, hw) / w.sum()), float(1.0 / math.sqrt(w.sum()))
        else:
            mean, mean_err = float(hw.mean()), 0.0
        excess = mean - law.h0_kg_m
        if excess > max(n_sigma * math.hypot(mean_err, h0_err), rel_tol * law.h0_kg_m):
            return True
    return False


def common_slope(xs: list[np.ndarray], ys: list[np.ndarray]) -> tuple[float, float]:
    """One slope shared by several bins, each with its own intercept (fixed effects).

    Fits ``y_ib = a_b + h x_ib`` by least squares: with ``x`` and ``y`` centred within
    each bin, ``h = sum_b Sxy_b / sum_b Sxx_b``, which is the mean of the bins'
    slopes weighted by their ``Sxx_b`` (exact, noise-free weights: a bin whose
    few residuals happen to be small does not dominate, as it would with weights
    from the bins' own estimated errors).

    Parameters
    ----------
    xs, ys : list of ndarray
        The bins' regressor (v^2) and response (m (g - a)) values.

    Returns
    -------
    h, h_err : float
        Common slope and its standard error from the pooled residuals
        (``N - B - 1`` degrees of freedom); NaN when there is no bin.
    """
    if not xs:
        return math.nan, math.nan
    sxx = sxy = 0.0
    centred = []
    for x, y in zip(xs, ys):
        xc, yc = x - x.mean(), y - y.mean()
        centred.append((xc, yc))
        sxx += float(np.dot(xc, xc))
        sxy += float(np.dot(xc, yc))
    if sxx <= 0:
        return math.nan, math.nan
    h = sxy / sxx
    rss = sum(float(np.dot(yc - h * xc, yc - h * xc)) for xc, yc in centred)
    dof = sum(len(x) for x in xs) - len(xs) - 1
    err = math.sqrt(rss / dof / sxx) if dof > 0 else math.nan
    return h, err


def plateau_start(xs: list[np.ndarray], ys: list[np.ndarray], *,
                  window_bins: int = DEFAULT_PLATEAU_WINDOW_BINS,
                  n_sigma: float = DEFAULT_PLATEAU_N_SIGMA,
                  rel_tol: float = DEFAULT_PLATEAU_REL_TOL) -> int:
    """Index of the first bin of the h(z) plateau among candidate bins ordered by depth.

    Windows of ``window_bins`` consecutive bins are compared, from the shallowest
    on, with the slope common to all the candidates deeper than the window: the
    plateau starts at the first window that agrees with the rest within ``n_sigma``
    combined standard errors or within ``rel_tol`` of it. A transient decays with
    depth, so the first agreeing window ends it; a window that disagrees by chance
    only delays the start by one bin. The reference is everything deeper, not the
    deeper half alone: the last bins are the slow ones, with few trajectories and
    the largest errors, and a reference made of them alone moved the start of two
    transient-free noses of the paper-scale study by 5 and 1 bins (windows 1.6
    and 1.7 sigma from it; h0 +4.8 % and -2.0 % instead of +2.0 % and -2.5 %).
    With fewer than ``2 window_bins`` candidates there is nothing to compare and 0
    is returned; when no window of the shallower half agrees, its end is the
    plateau's start.

    Parameters
    ----------
    xs, ys : list of ndarray
        Each candidate bin's v^2 and m (g - a) values (see :func:`common_slope`).
    window_bins : int
    n_sigma : float
    rel_tol : float

    Returns
    -------
    int
    """
    n = len(xs)
    if n < 2 * window_bins:
        return 0
    half = n // 2
    for j in range(min(half, n - 2 * window_bins + 1)):
        h_w, e_w = common_slope(xs[j:j + window_bins], ys[j:j + window_bins])
        h_ref, e_ref = common_slope(xs[j + window_bins:], ys[j + window_bins:])
        if not (math.isfinite(h_w) and math.isfinite(h_ref)):
            continue
        e_w = e_w if math.isfinite(e_w) else 0.0
        e_ref = e_ref if math.isfinite(e_ref) else 0.0
        if abs(h_w - h_ref) <= max(n_sigma * math.hypot(e_w, e_ref), rel_tol * abs(h_ref)):
            return j
    return half

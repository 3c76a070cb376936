"""Truth dynamics of the synthetic world: the intruder's trajectory from impact to rest.

The intruder falls freely until its lowest point reaches the bed surface (``t = 0``,
speed ``v0``), then obeys the paper's force law (Clark, Petersen & Behringer, Eq. 1)
for the vertical motion, and the collisional model's torque and horizontal force for
the rest::

    m z''       = m g - f(z) - h(z) z'^2              (while z' > 0)
    m x''       = fx(theta, e) S(z) z'^2
    I_mom th''  = [tau(theta, e) S(z) + tau_kick(t)] z'^2

* ``z`` is the depth of the centre of mass below its position at impact (SPEC
  ``z_m``), ``e`` the immersion of the intruder's lowest point below the bed
  surface (``e = z`` at zero tilt).
* ``f(z) = (f0 + k z) min(1, z / H_f)``: a static term (Brzinski et al. 2013's
  depth-dependent friction) that ramps in while the nose enters (``H_f`` the nose
  height, at least one grain diameter).
* ``h(z) = h_sub(z) + A(s) h0 exp(-z / L)``: ``h_sub(z)`` is the collisional drag
  of the part of the collision surface already inside the bed (the model's
  ``B0 I + h_tip`` restricted to the submerged sides, at zero tilt), which rises to
  ``h0 = B0 I + h_tip`` once the nose is in; the second term is the impact
  transient of blunt noses, ``A(s) = A0 max(0, 1 - s / s_c)`` (``s`` the nose's
  aspect ratio, 2 L_nose / W for an ellipse), decaying over ``L`` ~ the nose
  height. Long noses thus start with ``h(0) = h_tip < h0`` and blunt ones with
  ``h(0) > h0``, as the paper observes (Sec. IV A).
* ``fx``, ``tau`` are :func:`photoimpact.model.collisional_load`'s horizontal force
  and torque per ``v^2`` of the *submerged* part of the tilted collision surface
  (the full surface once immersed), tabulated over tilt and immersion
  (:class:`photoimpact.model.SubmergedLoad`); ``S(z) = h(z) / h_sub(z)`` scales them like the
  vertical drag, so the force chains (:mod:`photoimpact.synth.chains`) that carry
  these forces agree with the dynamics.
* ``tau_kick`` is a small random torque (piecewise linear between Gaussian knots),
  the stochastic side of the collisions that seeds the rotational instability.

The vertical law neglects the O(theta^2) change of the vertical drag with tilt (the
paper's approximation, Sec. II B), so the truth ``h(z)`` is exactly the asked one.
The intruder comes to rest when ``z'`` reaches 0 where ``f(z) >= m g``: from then
on the static force holds it and everything stays still.

Integration is classical RK4 with a fixed step that divides the frame interval
(at most :data:`MAX_STEP_S`), aligned so that every frame time is a step: the
truth ``az`` of a frame is the force law at the integrated state.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass, fields, replace
from functools import lru_cache

import numpy as np
from scipy.optimize import brentq

from ..geometry import IntruderGeometry
from ..model import PAPER_B0_KG_M2, PAPER_TIP_A_KG_M, PAPER_TIP_B, SubmergedLoad, TipLaw

#: Longest RK4 step [s]. The fastest time scale of the dynamics is the nose entry
#: (>= 1 ms); with 20 us steps the RK4 truncation error is ~(0.02)^4 relative.
MAX_STEP_S = 2.0e-5
#: Tilt grid of the submerged-load table [rad]: +-90 deg in 0.5 deg steps.
TABLE_TILT_MAX_RAD = math.pi / 2
TABLE_TILT_STEP_RAD = math.radians(0.5)
#: Immersion step of the submerged-load table [m] (0.5 mm, a pixel of the paper's camera).
TABLE_IMMERSION_STEP_M = 5.0e-4
#: Mass of the paper's intruders [kg] (Clark et al., Sec. III B), for the default f0.
PAPER_MASS_KG = 0.219
#: Standard gravity [m/s^2].
GRAVITY_M_S2 = 9.81


@dataclass(frozen=True)
class WorldParameters:
    """Every parameter of the synthetic world, with units (written to ``world.json``).

    Attributes
    ----------
    b0_kg_m2 : float
        Collisional constant B0 [kg/m^2] (paper: 7.6, Fig. 8b).
    tip_a_kg_m, tip_b : float
        Tip law ``h_tip = a (1 - exp(-b s))`` [kg/m] (paper: 0.2 and 2, Eq. tipforce).
    f0_N : float
        Static force at zero depth once the nose is in [N]. Default ``m g`` of the
        paper's intruders (2.15 N): "f(z) ~ m g" early in the trajectory (Sec. IV B).
    k_N_m : float
        Depth gradient of the static force [N/m]. 110 N/m gives the typical stop
        depths (7-24 cm) and stop times (62-84 ms) for v0 = 2-6 m/s and s = 0-3,
        deeper for larger s at about the same stop time (Clark et al., Fig. 6).
        With the paper's h0 ~ 0.3-0.7 kg/m the drag alone would take the intruder
        far deeper, so f grows well above m g late in the trajectory; the term the
        paper's lambda_+ neglects, ``(f/m - g) / v^2``, is then not small there.
    transient_amplitude : float
        A0: impact excess of ``h`` over ``h0`` at z = 0 for a flat nose, in units of h0.
    transient_crossover_slope : float
        s_c: noses with aspect ratio above this have no impact excess.
    transient_length_factor : float
        Decay length of the excess in nose heights.
    transient_min_length_m : float
        Shortest decay length [m] (flat noses): two grain diameters.
    initial_tilt_rad : float
        Typical tilt at impact [rad] ("closely corresponds to theta = 0", Sec. III A;
        1 deg): its magnitude is uniform in [0.5, 1.5] times this, its sign random,
        so that every trajectory starts from a definite small tilt.
    torque_noise_kg : float
        Standard deviation of the random torque per v^2 [kg] (= N m s^2/m^2);
        1e-4 kg is the model torque of an s = 1.5 nose at ~0.15 deg of tilt.
    torque_noise_interval_s : float
        Spacing of the random torque's knots [s] (about a collision time).
    pre_impact_s : float
        Free fall shown before impact [s].
    rest_margin_s : float
        Frames kept after the intruder comes to rest [s].
    max_duration_s : float
        Longest trajectory after impact [s] (a world that never stops is cut here).
    collisions_per_diameter : float
        beta: mean number of simultaneously active collisions per grain diameter
        of leading surface (the paper's ``dn = beta dl / d``). 0.15 gives two or
        three chains per side, whose mean force ``B0 v^2 cos^2(phi) d / beta`` (1 N
        for s = 1.5 and 3.3 N for a flat nose at 3.55 m/s) lies where a grain's G^2
        rises with load (:data:`photoimpact.synth.photoelastic.F_SIGMA_N`).
    tip_active_collisions : float
        Mean number of simultaneously active collisions at the tip (1: a tip
        chain's mean force ``h_tip v^2`` is 2.4 N at 3.55 m/s).
    collision_gamma : float
        gamma: a collision lasts ``gamma d / (v cos phi)``, i.e. while the surface
        advances ``gamma d`` along its normal (0.5: half a grain).
    collision_strength_shape : float
        Shape k of the gamma distribution (mean 1) of collision strengths.
    chain_mean_length : float
        Mean of the geometric distribution of the chain lengths drawn [grains].
        Walks that find no way on end sooner and the intruder covers the grains
        nearest to it, so 14 gives a realised mean (truth's ``cluster_size``) of
        about 8-10 grains, the paper's "about ten" (Fig. 4; Clark et al. 2012).
    chain_force_decay : float
        Factor by which the force drops from one chain grain to the next (1: none).
    chain_min_cos : float
        A chain steps only to neighbours within ``arccos(chain_min_cos)`` of its direction.
    chain_direction_kappa : float
        Sharpness of the choice of the next grain: probability ``exp(kappa cos)``.
    """

    b0_kg_m2: float = PAPER_B0_KG_M2
    tip_a_kg_m: float = PAPER_TIP_A_KG_M
    tip_b: float = PAPER_TIP_B
    f0_N: float = PAPER_MASS_KG * GRAVITY_M_S2
    k_N_m: float = 110.0
    transient_amplitude: float = 1.5
    transient_crossover_slope: float = 1.0
    transient_length_factor: float = 1.0
    transient_min_length_m: float = 0.01
    initial_tilt_rad: float = math.radians(1.0)
    torque_noise_kg: float = 1.0e-4
    torque_noise_interval_s: float = 1.0e-3
    pre_impact_s: float = 2.5e-3
    rest_margin_s: float = 5.0e-3
    max_duration_s: float = 0.5
    collisions_per_diameter: float = 0.15
    tip_active_collisions: float = 1.0
    collision_gamma: float = 0.5
    collision_strength_shape: float = 4.0
    chain_mean_length: float = 14.0
    chain_force_decay: float = 1.0
    chain_min_cos: float = 0.3
    chain_direction_kappa: float = 4.0

    @property
    def tip_law(self) -> TipLaw:
        """The tip law of this world."""
        return TipLaw(a_kg_m=self.tip_a_kg_m, b=self.tip_b)

    def to_dict(self) -> dict:
        """Plain dict of the parameters (for ``world.json``)."""
        return asdict(self)

    def with_overrides(self, overrides: dict) -> "WorldParameters":
        """A copy with some parameters replaced (values converted to float).

        Raises
        ------
        ValueError
            For an unknown name, a value that is not a number, or an impossible value.
        """
        names = {f.name for f in fields(self)}
        values = {}
        for key, value in overrides.items():
            if key not in names:
                raise ValueError(f"unknown world parameter {key!r} (known: "
                                 f"{', '.join(sorted(names))})")
            try:
                values[key] = float(value)
            except (TypeError, ValueError):
                raise ValueError(f"world parameter {key}: not a number: {value!r}") from None
        out = replace(self, **values)
        out.validate()
        return out

    def validate(self) -> None:
        """Raise ``ValueError`` naming the first impossible parameter."""
        positive = ("b0_kg_m2", "transient_length_factor", "transient_min_length_m",
                    "torque_noise_interval_s", "max_duration_s", "collisions_per_diameter",
                    "tip_active_collisions", "collision_gamma", "collision_strength_shape",
                    "chain_mean_length", "chain_force_decay")
        for name in positive:
            value = getattr(self, name)
            if not (math.isfinite(value) and value > 0):
                raise ValueError(f"{name} must be finite and > 0, got {value!r}")
        non_negative = ("tip_a_kg_m", "tip_b", "f0_N", "k_N_m", "transient_amplitude",
                        "transient_crossover_slope", "initial_tilt_rad",
                        "torque_noise_kg", "pre_impact_s", "rest_margin_s")
        for name in non_negative:
            value = getattr(self, name)
            if not (math.isfinite(value) and value >= 0):
                raise ValueError(f"{name} must be finite and >= 0, got {value!r}")
        if self.chain_mean_length < 1:
            raise ValueError(f"chain_mean_length must be >= 1, got {self.chain_mean_length!r}")


def nose_aspect_ratio(geom: IntruderGeometry) -> float:
    """Aspect ratio of the nose: slope s of a triangle, ``2 L / W`` of an ellipse."""
    return 2.0 * geom.nose_height_m / geom.width_m


# ---------------------------------------------------------------------------
# the collisional load of the submerged part of the surface

@lru_cache(maxsize=32)
def _cached_table(intruder, b0_kg_m2: float, tip_a: float, tip_b: float) -> SubmergedLoad:
    return SubmergedLoad.build(IntruderGeometry(intruder), b0_kg_m2, TipLaw(tip_a, tip_b),
                               tilt_max_rad=TABLE_TILT_MAX_RAD, tilt_step_rad=TABLE_TILT_STEP_RAD,
                               immersion_step_m=TABLE_IMMERSION_STEP_M)


# ---------------------------------------------------------------------------
# the force law

class ForceLaw:
    """The world's force law for one intruder: f(z), h(z), and the tilted loads.

    Parameters
    ----------
    geom : IntruderGeometry
    params : WorldParameters
    gravity_m_s2 : float
    grain_diameter_m : float
        Mean grain diameter d [m] (shortest ramp of f).
    """

    def __init__(self, geom: IntruderGeometry, params: WorldParameters, gravity_m_s2: float,
                 grain_diameter_m: float):
        self.geom = geom
        self.params = params
        self.g = float(gravity_m_s2)
        self.m = geom.mass_kg
        self.i_mom = geom.moment_of_inertia_kg_m2
        self.table = _cached_table(geom.intruder, params.b0_kg_m2, params.tip_a_kg_m,
                                   params.tip_b)
        self.h_tip = params.tip_law.h_tip_kg_m(geom.intruder.slope) if geom.has_tip else 0.0
        # h_sub(z) at zero tilt, and h0 = B0 I + h_tip (the table at full immersion)
        i0 = int(np.argmin(np.abs(self.table.theta_grid)))
        self._hsub0 = self.table.fz_up[i0].copy()
        self.h0 = float(self._hsub0[-1])
        self.nose_height_m = geom.nose_height_m
        self.f_ramp_m = max(geom.nose_height_m, float(grain_diameter_m))
        aspect = nose_aspect_ratio(geom)
        sc = params.transient_crossover_slope
        self.transient_amplitude = params.transient_amplitude * (max(0.0, 1.0 - aspect / sc)
                                                                 if sc > 0 else 0.0)
        self.transient_length_m = max(params.transient_min_length_m,
                                      params.transient_length_factor * geom.nose_height_m)

    def h_sub(self, z: float) -> float:
        """Drag coefficient of the submerged nose at zero tilt [kg/m]."""
        if z <= 0.0:
            return 0.0
        e = min(z, self.table.immersion_grid[-1]) / self.table.immersion_step_m
        j = min(int(e), len(self._hsub0) - 2)
        b = e - j
        return (1 - b) * self._hsub0[j] + b * self._hsub0[j + 1]

    def h(self, z: float) -> float:
        """Velocity-squared drag coefficient h(z) [kg/m] (0 before impact)."""
        if z <= 0.0:
            return 0.0
        return self.h_sub(z) + self.transient_amplitude * self.h0 * math.exp(
            -z / self.transient_length_m)

    def scale(self, z: float) -> float:
        """S(z) = h(z) / h_sub(z): how much the submerged collisions are enhanced."""
        hs = self.h_sub(z)
        return self.h(z) / hs if hs > 0 else 1.0

    def f(self, z: float) -> float:
        """Static force f(z) [N] (0 before impact), ramped in over the nose height."""
        if z <= 0.0:
            return 0.0
        p = self.params
        return (p.f0_N + p.k_N_m * z) * min(1.0, z / self.f_ramp_m)

    def immersion(self, z: float, theta: float, lowest_at_impact: float) -> float:
        """Depth of the lowest point below the bed surface [m]."""
        return z + self.table.lowest_depth_m(theta) - lowest_at_impact

    def accelerations(self, z, vz, theta, lowest_at_impact, kick_kg):
        """``(az, ax, alpha)`` for a moving intruder (``vz`` > 0 after impact)."""
        v2 = vz * abs(vz)
        if z <= 0.0:
            return self.g, 0.0, 0.0
        hs = self.h_sub(z)
        h = hs + self.transient_amplitude * self.h0 * math.exp(-z / self.transient_length_m)
        az = self.g - (self.f(z) + h * v2) / self.m
        e = self.immersion(z, theta, lowest_at_impact)
        fx, _, tq = self.table.at(theta, e)
        s = h / hs if hs > 0 else 1.0
        ax = fx * s * v2 / self.m
        alpha = (tq * s + kick_kg) * v2 / self.i_mom
        return az, ax, alpha


# ---------------------------------------------------------------------------
# the trajectory

@dataclass
class Trajectory:
    """Truth trajectory on a fine time grid (every frame time is a grid point).

    Attributes
    ----------
    t_s : ndarray
        Grid times [s] after impact, from the first frame; frame ``k`` is grid
        point ``frame_index[k]``.
    z_m, x_m, theta_rad : ndarray
        COM depth and horizontal position relative to impact [m], tilt [rad].
    vz_m_s, vx_m_s, omega_rad_s : ndarray
        Their time derivatives.
    az_m_s2, ax_m_s2, alpha_rad_s2 : ndarray
        Second derivatives (the force law at the state).
    frame_t_s : ndarray
        Times of the frames [s].
    frame_index : ndarray of int
        Grid index of each frame.
    t_stop_s, z_stop_m : float
        When and where the intruder came to rest (NaN if it never did).
    theta_impact_rad : float
        Tilt at impact.
    lowest_at_impact_m : float
        Depth of the lowest point below the COM at impact [m].
    law : ForceLaw
    kick_knots_kg : ndarray
        Knots of the random torque (spacing ``params.torque_noise_interval_s``).
    """

    t_s: np.ndarray
    z_m: np.ndarray
    x_m: np.ndarray
    theta_rad: np.ndarray
    vz_m_s: np.ndarray
    vx_m_s: np.ndarray
    omega_rad_s: np.ndarray
    az_m_s2: np.ndarray
    ax_m_s2: np.ndarray
    alpha_rad_s2: np.ndarray
    frame_t_s: np.ndarray
    frame_index: np.ndarray
    t_stop_s: float
    z_stop_m: float
    theta_impact_rad: float
    lowest_at_impact_m: float
    law: ForceLaw
    kick_knots_kg: np.ndarray

    @property
    def n_frames(self) -> int:
        return len(self.frame_t_s)

    def frames(self) -> dict:
        """The state at every frame, as a dict of arrays (keys like the attributes)."""
        idx = self.frame_index
        keys = ("z_m", "x_m", "theta_rad", "vz_m_s", "vx_m_s", "omega_rad_s", "az_m_s2",
                "ax_m_s2", "alpha_rad_s2")
        out = {"t_s": self.frame_t_s.copy()}
        out.update({k: getattr(self, k)[idx].copy() for k in keys})
        return out

    def pose_at(self, t_s) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """``(x, z, theta)`` at arbitrary times (for motion blur), cubic Hermite.

        Before the first grid point the free fall is continued analytically.
        """
        t = np.atleast_1d(np.asarray(t_s, float))
        x = np.empty_like(t)
        z = np.empty_like(t)
        th = np.empty_like(t)
        grid = self.t_s
        j = np.clip(np.searchsorted(grid, t, side="right") - 1, 0, len(grid) - 2)
        h = grid[j + 1] - grid[j]
        u = np.clip((t - grid[j]) / h, 0.0, 1.0)
        h00 = 2 * u ** 3 - 3 * u ** 2 + 1
        h10 = u ** 3 - 2 * u ** 2 + u
        h01 = -2 * u ** 3 + 3 * u ** 2
        h11 = u ** 3 - u ** 2
        for out, p, v in ((x, self.x_m, self.vx_m_s), (z, self.z_m, self.vz_m_s),
                          (th, self.theta_rad, self.omega_rad_s)):
            out[:] = h00 * p[j] + h10 * h * v[j] + h01 * p[j + 1] + h11 * h * v[j + 1]
        before = t < grid[0]
        if np.any(before):
            dt = t[before] - grid[0]
            z[before] = self.z_m[0] + self.vz_m_s[0] * dt + 0.5 * self.az_m_s2[0] * dt ** 2
            x[before] = self.x_m[0]
            th[before] = self.theta_rad[0]
        after = t > grid[-1]
        if np.any(after):
            dt = t[after] - grid[-1]
            z[after] = self.z_m[-1] + self.vz_m_s[-1] * dt
            x[after] = self.x_m[-1] + self.vx_m_s[-1] * dt
            th[after] = self.theta_rad[-1] + self.omega_rad_s[-1] * dt
        return x, z, th


def _kick(knots: np.ndarray, interval: float, t: float) -> float:
    """Random torque per v^2 [kg]: linear between the knots (continuous for RK4)."""
    if t <= 0.0:
        return 0.0
    q = t / interval
    i = int(q)
    if i + 1 >= len(knots):
        return float(knots[-1])
    a = q - i
    return (1 - a) * knots[i] + a * knots[i + 1]


def simulate(geom: IntruderGeometry, v0_m_s: float, params: WorldParameters,
             rng: np.random.Generator, *, fps: float, gravity_m_s2: float = GRAVITY_M_S2,
             grain_diameter_m: float = 5.2e-3, duration_s: float | None = None,
             impact_phase: float | None = None) -> Trajectory:
    """Integrate the truth trajectory of one impact.

    Parameters
    ----------
    geom : IntruderGeometry
    v0_m_s : float
        Speed at impact [m/s] (> 0).
    params : WorldParameters
    rng : numpy.random.Generator
        Draws the tilt at impact, the random torque and the impact phase.
    fps : float
        Frame rate [1/s].
    gravity_m_s2, grain_diameter_m : float
        From the scene's bed.
    duration_s : float or None
        Time after impact to cover [s]; ``None``: until rest plus
        ``params.rest_margin_s`` (at most ``params.max_duration_s``).
    impact_phase : float or None
        Where impact falls between two frames, in [0, 1): the first frame after
        impact is at ``t = (1 - phase) / fps``. Random when ``None``.

    Returns
    -------
    Trajectory
    """
    if not (math.isfinite(v0_m_s) and v0_m_s > 0):
        raise ValueError(f"v0 must be finite and > 0, got {v0_m_s!r}")
    params.validate()
    law = ForceLaw(geom, params, gravity_m_s2, grain_diameter_m)
    g = law.g
    sign = 1.0 if rng.random() < 0.5 else -1.0
    theta0 = sign * params.initial_tilt_rad * float(rng.uniform(0.5, 1.5))
    phase = float(rng.random()) if impact_phase is None else float(impact_phase)
    t_limit = params.max_duration_s if duration_s is None else float(duration_s)
    n_knots = int(math.ceil(t_limit / params.torque_noise_interval_s)) + 2
    knots = rng.normal(0.0, 1.0, n_knots) * params.torque_noise_kg
    lowest0 = law.table.lowest_depth_m(theta0)

    frame_dt = 1.0 / fps
    n_sub = max(1, int(math.ceil(frame_dt / MAX_STEP_S)))
    dt = frame_dt / n_sub
    n_pre = int(math.ceil(params.pre_impact_s * fps))
    first_after = (1.0 - phase) * frame_dt          # time of the first frame after impact
    if first_after >= frame_dt:                     # phase 0: a frame exactly at impact
        first_after = 0.0
    n_pre_frames = n_pre if first_after > 0 else n_pre   # frames strictly before t = 0

    # grid: pre-impact frames (analytic free fall), t = 0, then the regular steps
    ts, states, accs = [], [], []
    for k in range(n_pre_frames, 0, -1):
        t = first_after - k * frame_dt
        if t >= 0:
            continue
        ts.append(t)
        states.append((v0_m_s * t + 0.5 * g * t * t, 0.0, theta0, v0_m_s + g * t, 0.0, 0.0))
        accs.append((g, 0.0, 0.0))
    state = np.array([0.0, 0.0, theta0, v0_m_s, 0.0, 0.0])   # z, x, th, vz, vx, om

    interval = params.torque_noise_interval_s

    def deriv(t, s):
        az, ax, al = law.accelerations(s[0], s[3], s[2], lowest0, _kick(knots, interval, t))
        return np.array([s[3], s[4], s[5], az, ax, al])

    def record(t, s, d=None):
        """Store a grid point; ``d`` its derivative (None: at rest)."""
        ts.append(t)
        states.append(tuple(s))
        accs.append((d[3], d[4], d[5]) if d is not None else (0.0, 0.0, 0.0))

    impact_index = len(ts)
    k1 = deriv(0.0, state)
    record(0.0, state, k1)
    # first partial interval up to the first frame after impact
    times = []
    if first_after > 0:
        n_first = max(1, int(math.ceil(first_after / MAX_STEP_S)))
        times.extend(first_after * (np.arange(1, n_first + 1) / n_first))
    t = 0.0
    t_stop = math.nan
    z_stop = math.nan
    k_step = 0
    rest = False
    t_end_limit = t_limit

    def rk4(t, s, h, d1):
        d2 = deriv(t + h / 2, s + h / 2 * d1)
        d3 = deriv(t + h / 2, s + h / 2 * d2)
        d4 = deriv(t + h, s + h * d3)
        return s + h / 6 * (d1 + 2 * d2 + 2 * d3 + d4)

    while True:
        if times:
            t_next = times.pop(0)
        else:
            k_step += 1
            t_next = first_after + k_step * dt
        if t_next > t_end_limit + 1e-12:
            break
        h = t_next - t
        if rest:
            record(t_next, state)
            t = t_next
            continue
        new = rk4(t, state, h, k1)
        k_new = deriv(t_next, new)
        if new[3] <= 0.0:
            # vz crosses 0 in this step: locate it on the cubic Hermite of vz
            a0, a1 = k1[3], k_new[3]
            v_a, v_b = state[3], new[3]

            def herm(u):
                return ((2 * u ** 3 - 3 * u ** 2 + 1) * v_a + (u ** 3 - 2 * u ** 2 + u) * h * a0
                        + (-2 * u ** 3 + 3 * u ** 2) * v_b + (u ** 3 - u ** 2) * h * a1)

            u_star = brentq(herm, 0.0, 1.0, xtol=1e-14) if herm(0.0) > 0 else 0.0
            hs = u_star * h
            at_stop = rk4(t, state, hs, k1) if hs > 0 else state.copy()
            at_stop[3] = 0.0
            if law.f(at_stop[0]) >= law.m * g:
                # the static force holds it: at rest from here on
                rest = True
                t_stop, z_stop = t + hs, float(at_stop[0])
                state = np.array([at_stop[0], at_stop[1], at_stop[2], 0.0, 0.0, 0.0])
                if duration_s is None:
                    t_end_limit = min(t_limit, t_stop + params.rest_margin_s)
                record(t_next, state)
                t = t_next
                continue
            new = at_stop          # held only momentarily: sinks on from rest
            k_new = deriv(t_next, new)
        state, k1, t = new, k_new, t_next
        record(t, state, k1)

    ts_arr = np.asarray(ts)
    st = np.asarray(states)
    ac = np.asarray(accs)
    # frames: the pre-impact samples and every n_sub-th step after the first frame
    post = np.arange(len(ts_arr))
    n_before = impact_index
    frame_idx = list(range(n_before))
    if first_after > 0:
        n_first = max(1, int(math.ceil(first_after / MAX_STEP_S)))
        start = impact_index + n_first
    else:
        start = impact_index
    frame_idx.extend(post[start::n_sub].tolist())
    frame_idx = np.asarray(frame_idx, dtype=np.int64)
    return Trajectory(
        t_s=ts_arr, z_m=st[:, 0], x_m=st[:, 1], theta_rad=st[:, 2], vz_m_s=st[:, 3],
        vx_m_s=st[:, 4], omega_rad_s=st[:, 5], az_m_s2=ac[:, 0], ax_m_s2=ac[:, 1],
        alpha_rad_s2=ac[:, 2], frame_t_s=ts_arr[frame_idx], frame_index=frame_idx,
        t_stop_s=t_stop, z_stop_m=z_stop, theta_impact_rad=theta0,
        lowest_at_impact_m=lowest0, law=law, kick_knots_kg=knots)

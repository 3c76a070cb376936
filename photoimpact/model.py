"""The collisional model of granular impact drag (Clark, Petersen & Behringer, Sec. II).

An intruder moving at speed ``v`` collides with force-chain clusters all along its
leading surface; a surface element ``dl`` whose outward normal makes the angle
``phi`` with the motion receives the mean force ``B0 v^2 cos^2(phi) dl`` along the
inward normal. Pointed noses get an extra *tip* force ``h_tip(s) v^2``, taken as
vertical, with the paper's fit ``h_tip = a (1 - exp(-b s))``.

All quantities here are "per v^2": forces in kg/m, torques in kg.

On top of the load, this module gives the model's predictions for one intruder:

* the shape factor ``I[C] = int dx / (1 + C'^2)`` (numerically for any nose,
  :func:`shape_factor`; closed forms :func:`shape_factor_triangle` and
  :func:`shape_factor_ellipse`), and the collisional drag ``h0 = B0 I + h_tip``;
* the torque integral ``J[C(x, theta)]`` of the real tilted collision surface
  (:func:`torque_integral_J`), its slope ``J1`` at zero tilt and the rotational
  growth constant ``Gamma = B0 J1 / I_mom`` with and without the tip;
* the growth rates ``lambda_pm``, the roots of ``lambda^2 - (h0/m) lambda - Gamma = 0``
  (:func:`lambda_roots`);
* :func:`predict`, the row of ``model.csv`` (SPEC.md) for a geometry and a set of
  :class:`ModelParameters` (B0 and the tip law, measured by ``fit``).

Examples
--------
>>> from photoimpact.scene import Intruder
>>> from photoimpact.geometry import IntruderGeometry
>>> g = IntruderGeometry(Intruder("triangle", 0.0965, 0.0107, 0.219, slope=1.0,
...                               tip_radius_m=0.0015))
>>> round(shape_factor_triangle(0.0965, 1.0), 5)
0.04825
>>> row = predict(g)
>>> row["stable"]
False
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from .geometry import SECTION_LEFT, SECTION_RIGHT, SECTION_TAIL, SECTION_TIP, IntruderGeometry

#: Collisional drag constant B0 [kg/m^2] (= N s^2/m per metre of I), Clark et al. Fig. 8(b).
PAPER_B0_KG_M2 = 7.6
#: Tip law amplitude a [kg/m] of h_tip = a (1 - exp(-b s)), Clark et al. Eq. (tipforce).
PAPER_TIP_A_KG_M = 0.2
#: Tip law rate b [-] of h_tip = a (1 - exp(-b s)), Clark et al. Eq. (tipforce).
PAPER_TIP_B = 2.0

#: Tilt step [rad] of the finite differences that give J1 = dJ/dtheta at 0. With the
#: two-level Richardson extrapolation of :func:`J1` the error is ~1e-10 relative for
#: the paper's triangles (truncation ~h^3, round-off ~1e-16 |J| / h).
J1_STEP_RAD = 1.0e-3
#: The default step is also kept below this fraction of a triangle's half opening angle
#: atan(1/s) (at larger tilts one side stops leading and J changes form; s > 500 only).
J1_TRIANGLE_STEP_FRACTION = 0.5
#: ... and below this fraction of (W/2)/L for an ellipse: its nearly vertical sides,
#: with a radius of curvature L^2/(W/2) at the junction, stop leading over a length
#: that grows as (theta L / (W/2))^2 relative to the nose, which the Richardson steps
#: do not remove once theta L/(W/2) is not small (1.8 % error in J1 at L/W = 1000 with
#: the plain step; < 1e-7 with this cap, measured in tests/test_stress.py).
J1_ELLIPSE_STEP_FRACTION = 0.02
#: J1 is known to ~1e-10 of its natural scale (lever arm x leading length, see
#: :func:`J1`); a computed |J1| below this fraction of that scale is round-off of an
#: exact zero (a flat nose has J = 0 for every tilt) and is reported as 0.
J1_RESOLUTION_REL = 1.0e-9
#: |q| = |(a/b)^2 - 1| below which the ellipse shape factor uses its Taylor series
#: (the closed form cancels there); 0.25^30 ~ 1e-18 bounds the truncated tail.
ELLIPSE_SERIES_MAX_Q = 0.25
#: Terms of that Taylor series.
ELLIPSE_SERIES_TERMS = 30

#: Columns of ``model.csv`` (SPEC.md), in order; :func:`predict` returns exactly these keys.
MODEL_COLUMNS = ("shape", "slope", "nose_length_m", "I_m", "z_cm_m", "I_mom_kg_m2",
                 "h0_model_kg_m", "J1_m2", "gamma_per_m2", "gamma_no_tip_per_m2",
                 "lambda_plus_per_m", "lambda_minus_per_m", "stable")


@dataclass(frozen=True)
class TipLaw:
    """Tip drag ``h_tip(s) = a (1 - exp(-b s))`` [kg/m] of a triangle of slope ``s``.

    Attributes
    ----------
    a_kg_m : float
        Asymptotic tip drag coefficient [kg/m] (paper: 0.2).
    b : float
        Rate in s (paper: 2).
    """

    a_kg_m: float = PAPER_TIP_A_KG_M
    b: float = PAPER_TIP_B

    def h_tip_kg_m(self, slope: float) -> float:
        """Tip drag coefficient [kg/m] for slope ``slope`` (0 for a flat nose)."""
        return self.a_kg_m * -math.expm1(-self.b * slope)


@dataclass(frozen=True)
class CollisionalLoad:
    """Mean collisional force and torque on an intruder, per unit v^2.

    Attributes
    ----------
    fx_kg_m : float
        Horizontal force / v^2 [kg/m], + towards +x.
    fz_up_kg_m : float
        Upward (decelerating) vertical force / v^2 [kg/m].
    torque_kg : float
        Torque about the COM / v^2 [kg] (N m s^2/m^2), positive when it increases theta.
    fn_left_kg_m, fn_right_kg_m : float
        Total normal force / v^2 on the left and right halves of the nose [kg/m].
    fz_left_kg_m, fz_right_kg_m, fz_tail_kg_m : float
        Upward components / v^2 of the left, right and tail-wall forces [kg/m].
    f_tip_kg_m : float
        Tip force / v^2 [kg/m] (vertical).
    """

    fx_kg_m: float
    fz_up_kg_m: float
    torque_kg: float
    fn_left_kg_m: float
    fn_right_kg_m: float
    fz_left_kg_m: float
    fz_right_kg_m: float
    fz_tail_kg_m: float
    f_tip_kg_m: float


def immersion_heights_m(geom: IntruderGeometry, theta_rad: float, surface) -> np.ndarray:
    """Height of each segment's midpoint above the intruder's lowest point [m].

    A segment is inside the bed once the lowest point's immersion below the bed
    surface reaches its height: the rule by which the synthetic world's collisions
    (:mod:`photoimpact.synth.dynamics`) and the fit's submersion correction
    (:class:`photoimpact.fit.photodrag.SideModel`) restrict the collision surface
    while the nose enters.

    Parameters
    ----------
    geom : IntruderGeometry
    theta_rad : float
        Tilt.
    surface : Surface
        ``geom.surface(theta_rad, ...)``.
    """
    return geom.lowest_depth_m(theta_rad) - surface.midpoints[:, 1]


def submerged_segments(geom: IntruderGeometry, theta_rad: float, immersion_m: float,
                       direction=(0.0, 1.0)):
    """The leading collision surface inside the bed, and whether the tip is.

    Parameters
    ----------
    geom : IntruderGeometry
    theta_rad : float
        Tilt.
    immersion_m : float
        Depth of the intruder's lowest point below the bed surface [m].
    direction : array_like
        Direction of motion.

    Returns
    -------
    surface : Surface
        Leading segments whose midpoint lies below the bed surface
        (:func:`immersion_heights_m`).
    tip_in : bool
        Whether the tip touches the bed (``immersion_m > 0``).
    """
    surf = geom.surface(theta_rad, direction)
    return surf.select(immersion_heights_m(geom, theta_rad, surf) <= immersion_m), \
        immersion_m > 0


def segment_forces(surface, b0_kg_m2: float) -> tuple[np.ndarray, np.ndarray]:
    """Each leading segment's normal load ``B0 cos^2(phi) dl`` [kg/m] and force per v^2.

    Returns ``w`` (M,) and ``force`` (M, 2), the x and z (down) components of
    ``-w n`` (n outward).
    """
    w = b0_kg_m2 * surface.cos_phi ** 2 * surface.lengths_m
    return w, -surface.normals * w[:, None]


def _cumulative_submerged(geom: IntruderGeometry, theta_rad: float, b0_kg_m2: float,
                          direction=(0.0, 1.0)):
    """One tilt's segments sorted by immersion height, and their loads summed up to each.

    Returns the sorted heights (M,) and the cumulative sums (5, M + 1), a leading 0
    for no segment: horizontal force, upward force, torque about the COM (all
    sections), upward force of the left and of the right half, per v^2. Row ``k``
    at ``searchsorted(heights, e, side="right")`` is the load of the part of the
    surface inside the bed at immersion ``e``.
    """
    surf = geom.surface(theta_rad, direction)
    height = immersion_heights_m(geom, theta_rad, surf)
    _, force = segment_forces(surf, b0_kg_m2)
    r = surf.midpoints
    torque = r[:, 1] * force[:, 0] - r[:, 0] * force[:, 1]
    order = np.argsort(height, kind="stable")
    up = -force[order, 1]
    sums = [np.cumsum(force[order, 0]), np.cumsum(up), np.cumsum(torque[order])]
    sums += [np.cumsum(np.where(surf.section[order] == sec, up, 0.0))
             for sec in (SECTION_LEFT, SECTION_RIGHT)]
    return height[order], np.array([np.concatenate([[0.0], c]) for c in sums])


def submerged_side_drag(geom: IntruderGeometry, theta_rad: float, immersion_m, *,
                        b0_kg_m2: float = PAPER_B0_KG_M2,
                        direction=(0.0, 1.0)) -> tuple[np.ndarray, np.ndarray]:
    """Upward collisional force per v^2 of each nose half while the nose enters.

    The sums of :func:`collisional_load`'s ``fz_left_kg_m`` and ``fz_right_kg_m``
    over the segments inside the bed (:func:`submerged_segments`), for many
    immersions at once (one surface, sorted by height, summed cumulatively).

    Parameters
    ----------
    geom : IntruderGeometry
    theta_rad : float
        Tilt.
    immersion_m : array_like
        Depths of the lowest point below the bed surface [m].
    b0_kg_m2 : float
        Collisional constant B0 [kg/m^2].
    direction : array_like
        Direction of motion.

    Returns
    -------
    fz_left_kg_m, fz_right_kg_m : ndarray
        One value per immersion.
    """
    heights, sums = _cumulative_submerged(geom, theta_rad, b0_kg_m2, direction)
    # segments at or below each immersion: the cumulative sums up to the last of them
    count = np.searchsorted(heights, np.asarray(immersion_m, float), side="right")
    return sums[3][count], sums[4][count]


@dataclass(frozen=True)
class SubmergedLoad:
    """The collisional load of the submerged collision surface, tabulated over tilt and immersion.

    The sums of :func:`collisional_load` (each leading segment receives
    ``B0 cos^2(phi) dl`` along its inward normal; the tip ``h_tip`` straight up at
    the tip point once the immersion is positive) restricted to the segments inside
    the bed (:func:`submerged_segments`), per v^2; at full immersion it is exactly
    ``collisional_load``. The synthetic world's dynamics and the fit's tilt and entry
    corrections of the sides' drag read this one table, each on its own grid.

    Attributes
    ----------
    theta_grid, immersion_grid : ndarray
        Uniform grids [rad], [m] (immersion from 0 to full immersion at any tilt).
    tilt_step_rad, immersion_step_m : float
        Their steps.
    fx, fz_up, torque : ndarray, shape (n_theta, n_immersion)
        Horizontal force [kg/m], upward force [kg/m] and torque [kg] per v^2, the
        tip's included.
    fz_left, fz_right : ndarray, shape (n_theta, n_immersion)
        Upward force of each half's sides [kg/m] per v^2 (no tip).
    lowest_depth : ndarray, shape (n_theta,)
        Depth of the lowest point below the COM [m] at each tilt.

    Notes
    -----
    Column 0 of the immersion grid holds the limit ``e -> 0+`` (the tip in, the
    sides not yet); the load is 0 only for ``e <= 0``, which :meth:`at` handles.
    """

    theta_grid: np.ndarray
    immersion_grid: np.ndarray
    tilt_step_rad: float
    immersion_step_m: float
    fx: np.ndarray
    fz_up: np.ndarray
    torque: np.ndarray
    fz_left: np.ndarray
    fz_right: np.ndarray
    lowest_depth: np.ndarray

    @classmethod
    def build(cls, geom: IntruderGeometry, b0_kg_m2: float, tip: TipLaw | None, *,
              tilt_max_rad: float, tilt_step_rad: float,
              immersion_step_m: float) -> "SubmergedLoad":
        """Tabulate the load on ``[-tilt_max_rad, tilt_max_rad]`` (about 0.1 s for the
        paper's intruders on a 0.5 deg by 0.5 mm grid).

        Parameters
        ----------
        geom : IntruderGeometry
        b0_kg_m2 : float
            Collisional constant B0 [kg/m^2].
        tip : TipLaw or None
            Tip law (None: no tip force).
        tilt_max_rad, tilt_step_rad : float
            Half range and step of the tilt grid [rad].
        immersion_step_m : float
            Step of the immersion grid [m].
        """
        n_theta = int(round(2 * tilt_max_rad / tilt_step_rad)) + 1
        if n_theta < 2 or abs((n_theta - 1) * tilt_step_rad - 2 * tilt_max_rad) \
                > 1e-9 * tilt_max_rad or not immersion_step_m > 0:
            raise ValueError("the tilt step must divide [-tilt_max_rad, tilt_max_rad] and "
                             "the immersion step be > 0")
        thetas = np.linspace(-tilt_max_rad, tilt_max_rad, n_theta)
        h_tip = tip.h_tip_kg_m(geom.intruder.slope) if (tip is not None and geom.has_tip) else 0.0
        per_theta = [_cumulative_submerged(geom, float(th), b0_kg_m2) for th in thetas]
        e_full = max([0.0] + [float(h[-1]) for h, _ in per_theta if len(h)])
        n_e = int(math.ceil(e_full / immersion_step_m)) + 2
        es = np.arange(n_e) * immersion_step_m
        tab = np.zeros((5, n_theta, n_e))
        for i, (height, sums) in enumerate(per_theta):
            tab[:, i] = sums[:, np.searchsorted(height, es, side="right")]
        tip_x = np.array([float(geom.tip_point(float(th))[0]) for th in thetas])
        tab[1] += h_tip
        tab[2] += h_tip * tip_x[:, None]         # tip force (0, -h_tip) at the tip point
        lows = np.array([geom.lowest_depth_m(float(th)) for th in thetas])
        return cls(thetas, es, float(tilt_step_rad), float(immersion_step_m), *tab, lows)

    def _locate(self, theta: float, immersion: float):
        t = (min(max(theta, self.theta_grid[0]), self.theta_grid[-1]) - self.theta_grid[0]) \
            / self.tilt_step_rad
        i = min(int(t), len(self.theta_grid) - 2)
        a = t - i
        if immersion <= 0.0:
            return i, a, 0, 0.0, False
        e = min(immersion, self.immersion_grid[-1]) / self.immersion_step_m
        j = min(int(e), len(self.immersion_grid) - 2)
        return i, a, j, e - j, True

    @staticmethod
    def _bilinear(table: np.ndarray, i, a, j, b):
        return ((1 - a) * ((1 - b) * table[i, j] + b * table[i, j + 1])
                + a * ((1 - b) * table[i + 1, j] + b * table[i + 1, j + 1]))

    def at(self, theta: float, immersion: float) -> tuple[float, float, float]:
        """``(fx, fz_up, torque)`` per v^2 at a tilt and immersion (bilinear; 0 above the bed)."""
        i, a, j, b, inside = self._locate(theta, immersion)
        if not inside:
            return 0.0, 0.0, 0.0
        return (self._bilinear(self.fx, i, a, j, b), self._bilinear(self.fz_up, i, a, j, b),
                self._bilinear(self.torque, i, a, j, b))

    def side_drag(self, theta_rad, immersion_m) -> np.ndarray:
        """Upward force of both halves' sides per v^2 [kg/m] at many tilts and immersions.

        Bilinear like :meth:`at`, the tilt and immersion clipped to the grid (0 at or
        above the bed, where the sides are out).
        """
        th = np.clip(np.asarray(theta_rad, float), self.theta_grid[0], self.theta_grid[-1])
        e = np.clip(np.asarray(immersion_m, float), 0.0, self.immersion_grid[-1])
        t = (th - self.theta_grid[0]) / self.tilt_step_rad
        i = np.minimum(t.astype(np.int64), len(self.theta_grid) - 2)
        u = e / self.immersion_step_m
        j = np.minimum(u.astype(np.int64), len(self.immersion_grid) - 2)
        sides = self.fz_left + self.fz_right
        return np.where(e > 0, self._bilinear(sides, i, t - i, j, u - j), 0.0)

    def lowest_depth_m(self, theta_rad):
        """Depth of the lowest point below the COM [m] (linear in the tilt grid; the
        grid's end values beyond it)."""
        if np.ndim(theta_rad) == 0:
            t = (min(max(theta_rad, self.theta_grid[0]), self.theta_grid[-1])
                 - self.theta_grid[0]) / self.tilt_step_rad
            i = min(int(t), len(self.theta_grid) - 2)
            a = t - i
            return (1 - a) * self.lowest_depth[i] + a * self.lowest_depth[i + 1]
        return np.interp(np.asarray(theta_rad, float), self.theta_grid, self.lowest_depth)


def collisional_load(geom: IntruderGeometry, theta_rad: float = 0.0, *,
                     b0_kg_m2: float = PAPER_B0_KG_M2, tip: TipLaw | None = TipLaw(),
                     direction=(0.0, 1.0), immersion_m: float | None = None) -> CollisionalLoad:
    """Integrate the collisional force and torque over the tilted collision surface.

    Parameters
    ----------
    geom : IntruderGeometry
    theta_rad : float
        Tilt of the intruder (SPEC sign: + when the tip lies on the +x side).
    b0_kg_m2 : float
        Collisional constant B0 [kg/m^2].
    tip : TipLaw or None
        Tip law; ``None`` leaves the tip out (the paper's "without tip").
    direction : array_like, shape (2,)
        Direction of motion (x, z); default straight down.
    immersion_m : float, optional
        Depth of the lowest point below the bed surface [m]: only the part of the
        surface inside the bed collides (:func:`submerged_segments`), the tip once
        the immersion is positive. Default: the whole surface (the nose submerged).

    Returns
    -------
    CollisionalLoad

    Notes
    -----
    Each leading segment contributes ``dF = -B0 cos^2(phi) n dl`` (n outward) at its
    midpoint r, and the torque ``tau = z F_x - x F_z`` (x right, z down), which is
    the component that increases theta. The tip force ``h_tip`` acts straight up
    (-z) at the tip point (Clark et al., Eq. tip-torque).
    """
    if immersion_m is None:
        surf, tip_in = geom.surface(theta_rad, direction), True
    else:
        surf, tip_in = submerged_segments(geom, theta_rad, float(immersion_m), direction)
    w, force = segment_forces(surf, b0_kg_m2)
    r = surf.midpoints
    torque_seg = r[:, 1] * force[:, 0] - r[:, 0] * force[:, 1]
    sec = surf.section
    fz_up = -force[:, 1]
    h_tip = (tip.h_tip_kg_m(geom.intruder.slope)
             if (tip is not None and geom.has_tip and tip_in) else 0.0)
    tip_xz = geom.tip_point(theta_rad)
    # tip force (0, -h_tip) at tip_xz: torque = z*0 - x*(-h_tip)
    torque = float(torque_seg.sum()) + h_tip * float(tip_xz[0])
    left, right, tail = sec == SECTION_LEFT, sec == SECTION_RIGHT, sec == SECTION_TAIL
    assert not np.any(sec == SECTION_TIP), "the collision surface has no tip segments"
    return CollisionalLoad(
        fx_kg_m=float(force[:, 0].sum()),
        fz_up_kg_m=float(fz_up.sum()) + h_tip,
        torque_kg=torque,
        fn_left_kg_m=float(w[left].sum()),
        fn_right_kg_m=float(w[right].sum()),
        fz_left_kg_m=float(fz_up[left].sum()),
        fz_right_kg_m=float(fz_up[right].sum()),
        fz_tail_kg_m=float(fz_up[tail].sum()),
        f_tip_kg_m=h_tip,
    )


# ---------------------------------------------------------------------------
# shape factor I[C]

def _check_positive(name: str, value: float) -> float:
    value = float(value)
    if not (math.isfinite(value) and value > 0):
        raise ValueError(f"{name} must be finite and > 0, got {value!r}")
    return value


def shape_factor_triangle(width_m: float, slope: float) -> float:
    """Shape factor of a triangular nose, ``I = W / (1 + s^2)`` [m] (Clark et al. Eq. 5).

    Parameters
    ----------
    width_m : float
        Width W of the nose [m].
    slope : float
        Side slope s = |C'| (0 for a flat bottom).

    Returns
    -------
    float
    """
    width_m = _check_positive("width_m", width_m)
    slope = float(slope)
    if not (math.isfinite(slope) and slope >= 0):
        raise ValueError(f"slope must be finite and >= 0, got {slope!r}")
    return width_m / (1.0 + slope * slope)


def _ellipse_series(q: float) -> float:
    """``G(q) = 3 F(q) / 2 = sum_n 3 (-q)^n / ((2n+1)(2n+3))``, with ``G(0) = 1`` exactly.

    ``F(q) = ((q+1) g(q) - 1) / q`` is the reduced ellipse shape factor; this
    series converges for ``|q| < 1`` and is used near ``q = 0``, where the closed
    form is 0/0.
    """
    total = 0.0
    for n in range(ELLIPSE_SERIES_TERMS - 1, 0, -1):   # Horner, smallest terms first
        total = 3.0 / ((2 * n + 1) * (2 * n + 3)) - q * total
    return 1.0 - q * total


def shape_factor_ellipse(half_width_m: float, nose_length_m: float) -> float:
    """Shape factor of a half-elliptical nose, the paper's ``I(a, b)`` [m] (Eq. 6).

    With ``a`` the vertical semi-axis (``nose_length_m``), ``b = W/2``
    (``half_width_m``) and ``q = (a/b)^2 - 1``::

        I = 2 b F(q),   F(q) = ((q + 1) g(q) - 1) / q,
        g(q) = arctan(sqrt q) / sqrt q       (q > 0, a > b)
             = artanh(sqrt -q) / sqrt -q     (q < 0, a < b)

    ``I(R, R) = 4 R / 3`` for a circle.

    Parameters
    ----------
    half_width_m : float
        Horizontal semi-axis b = W/2 [m].
    nose_length_m : float
        Vertical semi-axis a [m].

    Returns
    -------
    float
        Shape factor [m], accurate to ~1e-15 relative for a/b from 1e-6 to 1e6.

    Notes
    -----
    The formula is evaluated by hand (no library has it) in forms that do not
    cancel: near ``a = b`` (``|q| < ELLIPSE_SERIES_MAX_Q``) by the Taylor series
    ``F(q) = sum_{m>=1} (-1)^(m+1) 2 q^(m-1) / (4 m^2 - 1)``; for ``a < b`` with
    ``y = sqrt(1 - (a/b)^2)`` computed as ``sqrt((1 - r)(1 + r))`` and
    ``artanh y = log((1 + y) / r)`` (exact identity, since ``1 - y^2 = r^2``),
    which stays accurate as ``y -> 1`` where ``atanh(y)`` of a rounded ``y``
    would not; ``q = (r - 1)(r + 1)`` everywhere.
    """
    b = _check_positive("half_width_m", half_width_m)
    a = _check_positive("nose_length_m", nose_length_m)
    r = a / b
    q = (r - 1.0) * (r + 1.0)
    if abs(q) < ELLIPSE_SERIES_MAX_Q:
        return (4.0 * b / 3.0) * _ellipse_series(q)
    if q > 0:
        root = math.sqrt(q)
        g = math.atan(root) / root
        f = (r * r * g - 1.0) / q
    else:
        y2 = (1.0 - r) * (1.0 + r)          # -q, without cancellation
        y = math.sqrt(y2)
        g = math.log((1.0 + y) / r) / y     # artanh(y) / y
        f = (1.0 - r * r * g) / y2
    return 2.0 * b * f


def shape_factor_exact(geom: IntruderGeometry) -> float:
    """Closed-form shape factor of the intruder's nose [m] (triangle or ellipse).

    Parameters
    ----------
    geom : IntruderGeometry

    Returns
    -------
    float
        ``W / (1 + s^2)`` for a triangle, ``I(a = nose_length_m, b = W/2)`` for an ellipse.
    """
    it = geom.intruder
    if it.shape == "triangle":
        return shape_factor_triangle(it.width_m, it.slope)
    return shape_factor_ellipse(it.width_m / 2.0, it.nose_length_m)


def shape_factor(geom: IntruderGeometry, theta_rad: float = 0.0) -> float:
    """Shape factor ``I = sum cos^3(phi) dl`` [m] of the collision surface, any nose.

    This is the upward collisional force per ``B0 v^2`` at tilt ``theta_rad``
    (:func:`collisional_load` with ``B0 = 1`` and no tip): at zero tilt it is
    ``int dx / (1 + C'^2)`` of the paper's Eq. (4); tilted, it includes the tail
    wall that then leads.

    Parameters
    ----------
    geom : IntruderGeometry
    theta_rad : float
        Tilt (SPEC sign).

    Returns
    -------
    float
        Exact for triangles (straight sides); for an ellipse, the polygon's value
        (relative error ~ (segment / radius)^2).
    """
    return collisional_load(geom, theta_rad, b0_kg_m2=1.0, tip=None).fz_up_kg_m


# ---------------------------------------------------------------------------
# torque integral J, J1 and Gamma

def torque_integral_J(geom: IntruderGeometry, theta_rad: float, tip: TipLaw | None = None,
                      b0_kg_m2: float = 1.0) -> float:
    """Torque about the COM per ``B0 v^2`` of the tilted intruder, ``J[C(x, theta)]`` [m^2].

    Integrates ``r x n cos^2(phi) dl`` over the real collision surface at tilt
    ``theta_rad`` (Clark et al. Eq. torque-tot2, not its small-angle form):
    positive when the torque increases ``theta``.

    Parameters
    ----------
    geom : IntruderGeometry
    theta_rad : float
        Tilt (SPEC sign).
    tip : TipLaw or None
        Include the tip force ``h_tip v^2`` (vertical, at the tip point); ``None``
        gives the pure geometric integral.
    b0_kg_m2 : float
        B0 [kg/m^2]; only matters with a tip (the tip's torque enters as ``tau_t / B0``).

    Returns
    -------
    float
    """
    b0_kg_m2 = _check_positive("b0_kg_m2", b0_kg_m2)
    load = collisional_load(geom, theta_rad, b0_kg_m2=b0_kg_m2, tip=tip)
    return load.torque_kg / b0_kg_m2


def J1(geom: IntruderGeometry, *, tip: TipLaw | None = None, b0_kg_m2: float = 1.0,
       step_rad: float | None = None) -> float:
    """``J1 = dJ/dtheta`` at ``theta = 0`` [m^2] (Clark et al. Eq. J-expansion).

    Parameters
    ----------
    geom : IntruderGeometry
    tip : TipLaw or None
        As in :func:`torque_integral_J`.
    b0_kg_m2 : float
        As in :func:`torque_integral_J`.
    step_rad : float, optional
        Largest tilt step of the finite differences [rad]; default
        :data:`J1_STEP_RAD`, made smaller for very long noses
        (:data:`J1_TRIANGLE_STEP_FRACTION`, :data:`J1_ELLIPSE_STEP_FRACTION`).

    Returns
    -------
    float
        ``J1 > 0``: the intruder is unstable to small tilts.

    Notes
    -----
    ``J`` is odd in theta but not analytic at 0: the tail wall that leads when
    tilted adds a term ``c theta |theta|``, so a plain central difference
    ``D(h) = (J(h) - J(-h)) / 2h = J1 + c h + d h^2 + ...`` is only first order.
    Two Richardson steps on ``D(h), D(h/2), D(h/4)`` remove the ``h`` and ``h^2``
    terms. A result below ``J1_RESOLUTION_REL`` times the torque scale
    ``max|r| (leading length + h_tip / B0)`` is round-off and returned as 0.0, so
    that a marginal shape (flat nose) is not called unstable by the sign of noise.
    For an ellipse, ``J1`` is that of the polygon (relative error ~1e-5 at the
    default 0.1 mm segments).
    """
    if step_rad is None:
        step_rad = J1_STEP_RAD
        it = geom.intruder
        if it.shape == "triangle" and it.slope > 0:
            step_rad = min(step_rad, J1_TRIANGLE_STEP_FRACTION * math.atan(1.0 / it.slope))
        elif it.shape == "ellipse":
            step_rad = min(step_rad, J1_ELLIPSE_STEP_FRACTION * geom.width_m / 2.0
                           / it.nose_length_m)
    step_rad = _check_positive("step_rad", step_rad)
    b0_kg_m2 = _check_positive("b0_kg_m2", b0_kg_m2)

    def central(h: float) -> float:
        return (torque_integral_J(geom, h, tip, b0_kg_m2)
                - torque_integral_J(geom, -h, tip, b0_kg_m2)) / (2.0 * h)

    d1, d2, d4 = central(step_rad), central(step_rad / 2.0), central(step_rad / 4.0)
    r1, r2 = 2.0 * d2 - d1, 2.0 * d4 - d2        # O(h^2)
    j1 = (4.0 * r2 - r1) / 3.0                    # O(h^3)
    lead = geom.surface(0.0)
    h_tip = tip.h_tip_kg_m(geom.intruder.slope) if (tip is not None and geom.has_tip) else 0.0
    r_max = float(np.max(np.hypot(lead.midpoints[:, 0], lead.midpoints[:, 1])))
    scale_m2 = r_max * (float(lead.lengths_m.sum()) + h_tip / b0_kg_m2)
    return 0.0 if abs(j1) <= J1_RESOLUTION_REL * scale_m2 else float(j1)


def gamma_per_m2(geom: IntruderGeometry, b0_kg_m2: float = PAPER_B0_KG_M2,
                 tip: TipLaw | None = TipLaw()) -> float:
    """Rotational growth constant ``Gamma = B0 J1 / I_mom`` [1/m^2] (Eq. theta-dynamics).

    With a tip law, ``J1`` includes the tip's torque ``F_t x_tip(theta) / B0``
    (Eqs. tip-torque and GammaSqr), with ``x_tip`` the lateral position of the
    real (rounded) tip; ``tip=None`` gives the paper's "without tip" curve.

    Parameters
    ----------
    geom : IntruderGeometry
    b0_kg_m2 : float
        Collisional constant B0 [kg/m^2].
    tip : TipLaw or None

    Returns
    -------
    float
        ``Gamma > 0`` is a rotational instability; ``theta'' = Gamma v^2 theta``.
    """
    b0_kg_m2 = _check_positive("b0_kg_m2", b0_kg_m2)
    return b0_kg_m2 * J1(geom, tip=tip, b0_kg_m2=b0_kg_m2) / float(geom.moment_of_inertia_kg_m2)


def h0_model(geom: IntruderGeometry, b0_kg_m2: float = PAPER_B0_KG_M2,
             tip: TipLaw | None = TipLaw()) -> float:
    """Model collisional drag coefficient ``h0 = B0 I + h_tip`` [kg/m].

    Parameters
    ----------
    geom : IntruderGeometry
    b0_kg_m2 : float
        Collisional constant B0 [kg/m^2].
    tip : TipLaw or None
        Tip law (only pointed noses have a tip); ``None`` for the sides alone.

    Returns
    -------
    float
        Uses the closed-form shape factor (:func:`shape_factor_exact`).
    """
    b0_kg_m2 = _check_positive("b0_kg_m2", b0_kg_m2)
    h_tip = tip.h_tip_kg_m(geom.intruder.slope) if (tip is not None and geom.has_tip) else 0.0
    return b0_kg_m2 * shape_factor_exact(geom) + h_tip


def lambda_roots(h0_kg_m: float, mass_kg: float, gamma_per_m2: float
                 ) -> tuple[float, float, bool]:
    """Growth rates of the tilt with depth, ``theta(z) ~ exp(lambda z)`` (Eq. lambda).

    Roots of ``lambda^2 - (h0/m) lambda - Gamma = 0``:
    ``lambda_pm = h0/2m +- sqrt((h0/2m)^2 + Gamma)``.

    Parameters
    ----------
    h0_kg_m : float
        Collisional drag coefficient h0 [kg/m].
    mass_kg : float
        Intruder mass m [kg].
    gamma_per_m2 : float
        Gamma [1/m^2].

    Returns
    -------
    lambda_plus_per_m, lambda_minus_per_m : float
        The roots [1/m], ``lambda_plus >= lambda_minus``; complex roots
        (``Gamma < -(h0/2m)^2``) are reported by their common real part h0/2m.
    stable : bool
        True when ``Gamma <= 0`` (SPEC.md ``model.csv``).

    Notes
    -----
    The root of larger magnitude comes from the formula and the other from the
    product of the roots, ``lambda_+ lambda_- = -Gamma``, so that ``lambda_-``
    keeps full precision when ``|Gamma| << (h0/2m)^2``; the square root is taken
    as ``hypot`` or a product of factors so that nothing overflows for huge
    ``Gamma`` or cancels when ``Gamma ~ -(h0/2m)^2``.
    """
    mass_kg = _check_positive("mass_kg", mass_kg)
    h0, gamma = float(h0_kg_m), float(gamma_per_m2)
    if not (math.isfinite(h0) and math.isfinite(gamma)):
        raise ValueError(f"h0_kg_m and gamma_per_m2 must be finite, got {h0!r}, {gamma!r}")
    beta = h0 / (2.0 * mass_kg)
    stable = gamma <= 0.0
    if gamma >= 0.0:
        root = math.hypot(beta, math.sqrt(gamma))          # sqrt(beta^2 + Gamma)
    else:
        g = math.sqrt(-gamma)
        if g > abs(beta):                                   # complex pair
            return beta, beta, True
        root = math.sqrt((abs(beta) - g) * (abs(beta) + g))
    big = beta + math.copysign(root, beta)                  # no cancellation
    if big == 0.0:                                          # beta = Gamma = 0
        return 0.0, 0.0, stable
    small = -gamma / big + 0.0                              # + 0.0: no "-0.0"
    lam_plus, lam_minus = (big, small) if big >= small else (small, big)
    return lam_plus, lam_minus, stable


# ---------------------------------------------------------------------------
# the row of model.csv

@dataclass(frozen=True)
class ModelParameters:
    """Parameters of the collisional model: measured by ``fit``, paper values by default.

    Attributes
    ----------
    b0_kg_m2 : float
        Collisional constant B0 [kg/m^2] (paper: 7.6, Fig. 9b).
    tip : TipLaw or None
        Tip drag law (paper: 0.2 (1 - exp(-2 s)) kg/m); ``None`` for no tip force.
    """

    b0_kg_m2: float = PAPER_B0_KG_M2
    tip: TipLaw | None = TipLaw()


def predict(geom: IntruderGeometry, params: ModelParameters = ModelParameters()) -> dict:
    """The model's predictions for one intruder: one row of ``model.csv`` (SPEC.md).

    Parameters
    ----------
    geom : IntruderGeometry or Intruder
        The intruder (an :class:`~photoimpact.scene.Intruder` is wrapped).
    params : ModelParameters
        B0 and the tip law.

    Returns
    -------
    dict
        Keys :data:`MODEL_COLUMNS`, in order: ``shape``, ``slope`` (None for an
        ellipse), ``nose_length_m`` (None for a triangle), ``I_m`` (closed form),
        ``z_cm_m``, ``I_mom_kg_m2``, ``h0_model_kg_m`` (``B0 I + h_tip``), ``J1_m2``
        (geometry only), ``gamma_per_m2`` (with the tip law of ``params``),
        ``gamma_no_tip_per_m2``, ``lambda_plus_per_m``, ``lambda_minus_per_m``
        (from ``h0_model`` and ``gamma``) and ``stable``.
    """
    if not isinstance(geom, IntruderGeometry):
        geom = IntruderGeometry(geom)
    it = geom.intruder
    b0 = _check_positive("b0_kg_m2", params.b0_kg_m2)
    h0 = h0_model(geom, b0, params.tip)
    j1 = J1(geom)
    i_mom = float(geom.moment_of_inertia_kg_m2)
    gamma_no_tip = b0 * j1 / i_mom
    gamma = gamma_per_m2(geom, b0, params.tip) if (params.tip is not None and geom.has_tip) \
        else gamma_no_tip
    lam_plus, lam_minus, stable = lambda_roots(h0, geom.mass_kg, gamma)
    row = {
        "shape": it.shape,
        "slope": it.slope,
        "nose_length_m": it.nose_length_m,
        "I_m": shape_factor_exact(geom),
        "z_cm_m": float(geom.z_cm_m),
        "I_mom_kg_m2": float(i_mom),
        "h0_model_kg_m": h0,
        "J1_m2": j1,
        "gamma_per_m2": gamma,
        "gamma_no_tip_per_m2": gamma_no_tip,
        "lambda_plus_per_m": lam_plus,
        "lambda_minus_per_m": lam_minus,
        "stable": stable,
    }
    assert tuple(row) == MODEL_COLUMNS
    return row

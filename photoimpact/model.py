"""The collisional model of granular impact drag (Clark, Petersen & Behringer, Sec. II).

An intruder moving at speed ``v`` collides with force-chain clusters all along its
leading surface; a surface element ``dl`` whose outward normal makes the angle
``phi`` with the motion receives the mean force ``B0 v^2 cos^2(phi) dl`` along the
inward normal. Pointed noses get an extra *tip* force ``h_tip(s) v^2``, taken as
vertical, with the paper's fit ``h_tip = a (1 - exp(-b s))``.

All quantities here are "per v^2": forces in kg/m, torques in kg.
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


def collisional_load(geom: IntruderGeometry, theta_rad: float = 0.0, *,
                     b0_kg_m2: float = PAPER_B0_KG_M2, tip: TipLaw | None = TipLaw(),
                     direction=(0.0, 1.0)) -> CollisionalLoad:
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
    surf = geom.surface(theta_rad, direction)
    w = b0_kg_m2 * surf.cos_phi ** 2 * surf.lengths_m
    force = -surf.normals * w[:, None]          # (M, 2): x, z (down) components
    r = surf.midpoints
    torque_seg = r[:, 1] * force[:, 0] - r[:, 0] * force[:, 1]
    sec = surf.section
    fz_up = -force[:, 1]
    h_tip = tip.h_tip_kg_m(geom.intruder.slope) if (tip is not None and geom.has_tip) else 0.0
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

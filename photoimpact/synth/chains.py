"""Collisions of the intruder with grain clusters, and the force chains they load.

This is the collisional model (Clark, Petersen & Behringer, Sec. II) made literal:

* Collisions arrive at random (Poisson) on the **submerged leading collision
  surface** (``IntruderGeometry.surface``): on average ``beta / d`` of them are active
  per unit surface length (the paper's ``dn = beta dl / d``), each pushing along the
  inward normal with a mean force ``B0 v^2 cos^2(phi) d / beta``, so the mean normal
  force per unit length is ``B0 v^2 cos^2(phi)``. A collision lasts
  ``gamma d / (v cos phi)``: while the surface advances ``gamma d`` along its
  normal. Arrivals are therefore counted in *travel* (the intruder's depth
  advance), ``beta cos(phi) / (gamma d^2)`` per unit length and unit travel, which
  keeps the active count exact however the speed changes.
* The **tip** of a pointed nose has its own collisions, ``n_tip`` active on
  average, each with mean force ``h_tip v^2 / n_tip`` (vertical, as the model
  takes it), lasting while the intruder advances ``gamma d``.
* A side collision that falls on the part of the sharp side that the rounded tip
  cuts off is placed at the tangent point of the arc (same normal).
* Every force is multiplied by ``S(z) = h(z) / h_sub(z)`` of the force law
  (:class:`~photoimpact.synth.dynamics.ForceLaw`), so that the chains carry the
  impact transient the dynamics feel. A collision's force follows a half-sine in
  its lifetime (mean 1) times a gamma-distributed strength (mean 1) times
  ``v(t)^2``: chains appear, brighten and fade.
* Each collision loads a **chain** of real grains of the packing: it starts at the
  visible grain touching the surface at the contact point and walks over the
  contact graph away from the intruder, at each step choosing among the neighbours
  within ``arccos(chain_min_cos)`` of the inward direction with probability
  ``exp(kappa cos)``, for a geometric number of grains of mean
  ``chain_mean_length`` (shorter where the packing gives no way on). Every grain
  of the chain carries the collision force (times ``chain_force_decay`` per step)
  as a diametral load along the chain (the line between its neighbours in the
  chain). Grains whose centre lies inside the intruder are displaced by it: they
  are neither drawn nor loaded; a chain whose grains get covered keeps the
  others, and one covered entirely restarts from the grains now at its
  contact point (the collision, and its force, go on).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from matplotlib.path import Path as PolygonPath
from numba import njit
from scipy.spatial import cKDTree

from ..geometry import (SECTION_LEFT, SECTION_RIGHT, SECTION_TAIL, IntruderGeometry,
                        rotation_matrix)
from .bed import Packing
from .dynamics import ForceLaw, WorldParameters

#: Tip collisions point along normals of the arc within this fraction of its half-angle.
TIP_FAN_FRACTION = 0.5
#: Farthest a chain's first grain may be from the contact point [grain radii].
FIRST_GRAIN_REACH_RADII = 2.0
#: Candidates examined for the first grain of a chain.
FIRST_GRAIN_CANDIDATES = 8


@dataclass
class Collision:
    """One active collision and the chain it loads.

    Attributes
    ----------
    section : int
        ``SECTION_LEFT``, ``SECTION_RIGHT``, ``SECTION_TAIL`` or ``-1`` for the tip.
    grains : ndarray of int
        Chain grains, from the intruder outwards.
    angles : ndarray
        Load axis of each grain [rad], from +u towards +r.
    unit_force_N_s2_m2 : float
        Force per ``v^2 S`` at the mean of the lifetime profile [N s^2/m^2]
        (includes the random strength).
    up_component : float
        Fraction of the normal force that pushes the intruder up (``n_z``; 1 at the tip).
    start_m, life_m : float
        Travel at arrival and travel length of the lifetime [m].
    contact_body_m, normal_body : ndarray, shape (2,)
        Contact point relative to the COM and inward direction of the chain, in the
        body frame (a chain whose grains all get covered restarts from there).
    """

    section: int
    grains: np.ndarray
    angles: np.ndarray
    unit_force_N_s2_m2: float
    up_component: float
    start_m: float
    life_m: float
    contact_body_m: np.ndarray
    normal_body: np.ndarray


@dataclass(frozen=True)
class FrameLoads:
    """What the bed carries in one frame.

    Attributes
    ----------
    grain_idx, force_N, load_angle_rad : ndarray
        Loaded grains (each once), their diametral loads [N] and load axes [rad].
    F_left_N, F_right_N : float
        Sum of the normal forces of the active collisions on each side of the nose.
    F_tip_N : float
        Sum of the tip collisions' forces (vertical).
    F_z_N : float
        Upward component of the nose's collision forces (sides and tip).
    F_tail_N : float
        Normal forces on the tail walls (they lead when the intruder is tilted).
    cluster_size : float
        Mean length [grains] of the chains of the nose's active collisions (NaN
        when there is none).
    n_chains : int
        Active chains of the nose carrying a non-zero force.
    """

    grain_idx: np.ndarray
    force_N: np.ndarray
    load_angle_rad: np.ndarray
    F_left_N: float
    F_right_N: float
    F_tip_N: float
    F_z_N: float
    F_tail_N: float
    cluster_size: float
    n_chains: int


def lifetime_shape(progress: float) -> float:
    """Force profile of a collision over its lifetime (half-sine of mean 1)."""
    return 0.5 * math.pi * math.sin(math.pi * min(max(progress, 0.0), 1.0))


@njit(cache=True)
def _chain_kernel(indptr, indices, centers, hidden, candidates, cu, cr, nu, nr, reach,
                  target, uniforms, min_cos, kappa):
    """Build one chain: first grain among ``candidates``, then the walk (see ChainWorld).

    Compiled because a frame can start tens of chains and each walk visits ~10
    grains with a handful of neighbours; the random numbers come in ``uniforms``
    (one per step) so the result is a deterministic function of the generator.

    Returns
    -------
    grains : ndarray of int64, angles : ndarray of float64, n : int
        The first ``n`` entries are the chain and the load axes [rad] in [0, pi).
    """
    grains = np.empty(max(target, 1), np.int64)
    angles = np.empty(max(target, 1), np.float64)
    # first grain: nearest candidate (candidates come sorted by distance) that is
    # visible, outside the contact and close enough to touch it
    first = -1
    for c in candidates:
        if hidden[c]:
            continue
        du = centers[c, 0] - cu
        dr = centers[c, 1] - cr
        if du * nu + dr * nr <= 0.0 or math.hypot(du, dr) > reach:
            continue
        first = c
        break
    if first < 0:
        return grains, angles, 0
    grains[0] = first
    n = 1
    cur = first
    weights = np.empty(64, np.float64)
    options = np.empty(64, np.int64)
    while n < target:
        m = 0
        best = -2.0
        for q in range(indptr[cur], indptr[cur + 1]):
            j = indices[q]
            if hidden[j]:
                continue
            used = False
            for t in range(n):
                if grains[t] == j:
                    used = True
                    break
            if used:
                continue
            su = centers[j, 0] - centers[cur, 0]
            sr = centers[j, 1] - centers[cur, 1]
            norm = math.hypot(su, sr)
            if norm == 0.0:
                continue
            cos = (su * nu + sr * nr) / norm
            if cos < min_cos or m >= 64:
                continue
            options[m] = j
            weights[m] = cos
            if cos > best:
                best = cos
            m += 1
        if m == 0:
            break
        total = 0.0
        for t in range(m):
            weights[t] = math.exp(kappa * (weights[t] - best))
            total += weights[t]
        x = uniforms[n] * total
        pick = m - 1
        acc = 0.0
        for t in range(m):
            acc += weights[t]
            if x < acc:
                pick = t
                break
        cur = options[pick]
        grains[n] = cur
        n += 1
    # load axes: the line between the points before and after each grain
    for k in range(n):
        if k == 0:
            pu, pr = cu, cr
        else:
            pu, pr = centers[grains[k - 1], 0], centers[grains[k - 1], 1]
        if k + 1 < n:
            qu, qr = centers[grains[k + 1], 0], centers[grains[k + 1], 1]
        else:
            qu, qr = centers[grains[k], 0], centers[grains[k], 1]
        a = math.atan2(qr - pr, qu - pu) % math.pi
        angles[k] = a
    return grains, angles, n


class ChainWorld:
    """Collisions and force chains along one trajectory, frame after frame.

    Parameters
    ----------
    geom : IntruderGeometry
    law : ForceLaw
        The trajectory's force law (for ``S(z)``).
    packing : Packing
    params : WorldParameters
    m_per_px : float
    surface_row : float
        Bed surface [px].
    grain_diameter_m : float
        Mean grain diameter d [m].
    rng : numpy.random.Generator
    """

    def __init__(self, geom: IntruderGeometry, law: ForceLaw, packing: Packing,
                 params: WorldParameters, m_per_px: float, surface_row: float,
                 grain_diameter_m: float, rng: np.random.Generator):
        self.geom = geom
        self.law = law
        self.packing = packing
        self.params = params
        self.mpp = float(m_per_px)
        self.surface_row = float(surface_row)
        self.d = float(grain_diameter_m)
        self.rng = rng
        self.active: list[Collision] = []
        self.travel_m = 0.0
        self.tree = cKDTree(packing.centers_px) if len(packing) else None
        self.r_min = float(packing.radii_px.min()) if len(packing) else 1.0
        self.r_max = float(packing.radii_px.max()) if len(packing) else 1.0
        it = geom.intruder
        self.rounded = geom.has_tip and (it.tip_radius_m or 0.0) > 0
        if self.rounded:
            s, r = it.slope, it.tip_radius_m
            self.cut_m = r * s                               # apex to tangent point
            self.arc_centre_body = geom.tip_body - np.array([0.0, r])
            self.tip_radius_m = r
            self.tip_half_angle = math.atan(s)
        p = params
        self.side_rate = p.collisions_per_diameter / (p.collision_gamma * self.d ** 2)
        self.side_unit = p.b0_kg_m2 * self.d / p.collisions_per_diameter
        self.tip_rate = p.tip_active_collisions / (p.collision_gamma * self.d)
        self.tip_unit = law.h_tip / p.tip_active_collisions

    # ------------------------------------------------------------------ geometry
    def _hidden(self, outline_px: np.ndarray) -> np.ndarray:
        """Grains whose centre lies inside the intruder outline."""
        c = self.packing.centers_px
        hidden = np.zeros(len(c), bool)
        lo, hi = outline_px.min(axis=0), outline_px.max(axis=0)
        near = np.flatnonzero(np.all((c >= lo) & (c <= hi), axis=1))
        if len(near):
            hidden[near] = PolygonPath(outline_px).contains_points(c[near])
        return hidden

    def _chain(self, contact_px: np.ndarray, normal: np.ndarray, hidden: np.ndarray):
        """Grains and load axes of a new chain at a contact point (None if no grain).

        The first grain is the visible grain nearest to the point one small radius
        out along the normal, with its centre on the outer side of the contact and
        within ``FIRST_GRAIN_REACH_RADII`` large radii of it; the walk follows.
        """
        if self.tree is None:
            return None
        p = self.params
        k = min(FIRST_GRAIN_CANDIDATES, len(self.packing))
        _, cand = self.tree.query(contact_px + normal * self.r_min, k=k)
        cand = np.atleast_1d(np.asarray(cand, dtype=np.int64))
        target = int(self.rng.geometric(1.0 / p.chain_mean_length))
        uniforms = self.rng.random(target)
        grains, angles, n = _chain_kernel(
            self.packing.contact_indptr, self.packing.contact_indices,
            self.packing.centers_px, hidden, cand, float(contact_px[0]), float(contact_px[1]),
            float(normal[0]), float(normal[1]), FIRST_GRAIN_REACH_RADII * self.r_max,
            target, uniforms, float(p.chain_min_cos), float(p.chain_direction_kappa))
        if n == 0:
            return None
        return grains[:n].copy(), angles[:n].copy()

    def _spawn(self, section: int, contact_px: np.ndarray, normal: np.ndarray,
               unit: float, up: float, start: float, life: float, hidden: np.ndarray,
               com_px: np.ndarray, theta: float):
        chain = self._chain(contact_px, normal, hidden)
        if chain is None:
            return
        strength = self.rng.gamma(self.params.collision_strength_shape,
                                  1.0 / self.params.collision_strength_shape)
        rot_t = rotation_matrix(theta).T          # world -> body
        self.active.append(Collision(section, chain[0], chain[1], unit * strength, up,
                                     start, life, rot_t @ ((contact_px - com_px) * self.mpp),
                                     rot_t @ normal))

    # ------------------------------------------------------------------ one frame
    def step(self, com_px: np.ndarray, theta_rad: float, z_m: float, vz_m_s: float,
             outline_px: np.ndarray) -> FrameLoads:
        """Advance to a frame and return what the bed carries in it.

        Parameters
        ----------
        com_px : array_like, shape (2,)
            Centre of mass (u, r) [px].
        theta_rad : float
            Tilt.
        z_m : float
            Depth of the COM below its position at impact [m] (the travel).
        vz_m_s : float
            Downward speed [m/s].
        outline_px : ndarray, shape (N, 2)
            Intruder outline in pixels at this instant.
        """
        com_px = np.asarray(com_px, float)
        hidden = self._hidden(outline_px)
        travel = max(0.0, float(z_m))
        d_travel = travel - self.travel_m
        prev = self.travel_m
        self.travel_m = max(self.travel_m, travel)
        p = self.params
        if d_travel > 0:
            self._arrivals(com_px, theta_rad, prev, d_travel, hidden)
        # age the collisions, drop finished ones and covered grains
        alive = []
        for c in self.active:
            if (self.travel_m - c.start_m) >= c.life_m:
                continue
            keep = ~hidden[c.grains]
            if not np.all(keep):
                c.grains = c.grains[keep]
                c.angles = c.angles[keep]
                if len(c.grains) == 0:
                    # the intruder pushed through the whole cluster: the collision
                    # goes on with the grains now at its contact point
                    rot = rotation_matrix(theta_rad)
                    chain = self._chain(com_px + (rot @ c.contact_body_m) / self.mpp,
                                        rot @ c.normal_body, hidden)
                    if chain is None:
                        continue
                    c.grains, c.angles = chain
            alive.append(c)
        self.active = alive
        v2 = max(0.0, float(vz_m_s)) ** 2
        scale = self.law.scale(travel) * v2
        f_left = f_right = f_tip = f_z = f_tail = 0.0
        lengths = []
        idx_all, f_all, a_all = [], [], []
        for c in self.active:
            prog = (self.travel_m - c.start_m) / c.life_m
            force = c.unit_force_N_s2_m2 * scale * lifetime_shape(prog)
            if force <= 0:
                continue
            if c.section == SECTION_LEFT:
                f_left += force
            elif c.section == SECTION_RIGHT:
                f_right += force
            elif c.section == SECTION_TAIL:
                f_tail += force
            else:
                f_tip += force
            if c.section != SECTION_TAIL:
                f_z += force * c.up_component
                lengths.append(len(c.grains))
            decay = p.chain_force_decay ** np.arange(len(c.grains))
            idx_all.append(c.grains)
            f_all.append(force * decay)
            a_all.append(c.angles)
        grain_idx, force_N, angle = _merge(idx_all, f_all, a_all)
        return FrameLoads(grain_idx, force_N, angle, f_left, f_right, f_tip, f_z, f_tail,
                          float(np.mean(lengths)) if lengths else math.nan, len(lengths))

    def _arrivals(self, com_px, theta, prev_travel, d_travel, hidden):
        """New collisions while the intruder advanced ``d_travel`` from ``prev_travel``."""
        geom, mpp, p = self.geom, self.mpp, self.params
        com_m = com_px * mpp
        surf = geom.surface(theta)
        depth_px = (com_m[1] + surf.midpoints[:, 1]) / mpp
        sub = surf.select(depth_px >= self.surface_row)
        life_side = p.collision_gamma * self.d
        if len(sub.lengths_m):
            weight = sub.cos_phi * sub.lengths_m
            expected = self.side_rate * d_travel * float(weight.sum())
            n_new = self.rng.poisson(expected)
            if n_new:
                cdf = np.cumsum(weight)
                picks = np.searchsorted(cdf, self.rng.random(n_new) * cdf[-1], side="right")
                picks = np.minimum(picks, len(weight) - 1)
                starts = prev_travel + self.rng.random(n_new) * d_travel
                apex_w = rotation_matrix(theta) @ geom.apex_body if self.rounded else None
                for j, start in zip(picks, starts):
                    mid = sub.midpoints[j]
                    normal = sub.normals[j]
                    sec = int(sub.section[j])
                    if self.rounded and sec != SECTION_TAIL:
                        rel = mid - apex_w
                        dist = math.hypot(*rel)
                        if dist < self.cut_m:
                            mid = apex_w + rel / max(dist, 1e-12) * self.cut_m
                    cos_phi = float(sub.cos_phi[j])
                    contact = (com_m + mid) / mpp
                    self._spawn(sec, contact, normal, self.side_unit * cos_phi ** 2,
                                float(normal[1]), start, life_side / cos_phi, hidden,
                                com_px, theta)
        if self.law.h_tip > 0 and self.rounded:
            n_tip = self.rng.poisson(self.tip_rate * d_travel)
            rot = rotation_matrix(theta)
            for _ in range(n_tip):
                psi = (2 * self.rng.random() - 1) * TIP_FAN_FRACTION * self.tip_half_angle
                n_body = np.array([math.sin(psi), math.cos(psi)])
                contact_m = com_m + rot @ (self.arc_centre_body + self.tip_radius_m * n_body)
                start = prev_travel + self.rng.random() * d_travel
                self._spawn(-1, contact_m / mpp, rot @ n_body, self.tip_unit, 1.0, start,
                            life_side, hidden, com_px, theta)
        elif self.law.h_tip > 0:
            # a sharp tip (radius 0): collisions at the apex, along the axis
            n_tip = self.rng.poisson(self.tip_rate * d_travel)
            rot = rotation_matrix(theta)
            for _ in range(n_tip):
                contact_m = com_m + rot @ geom.apex_body
                start = prev_travel + self.rng.random() * d_travel
                self._spawn(-1, contact_m / mpp, rot @ np.array([0.0, 1.0]), self.tip_unit,
                            1.0, start, life_side, hidden, com_px, theta)


def _merge(idx_all, f_all, a_all):
    """Loads of all chains, each grain once: forces add, the strongest sets the axis."""
    if not idx_all:
        return np.zeros(0, np.int64), np.zeros(0), np.zeros(0)
    idx = np.concatenate(idx_all)
    force = np.concatenate(f_all)
    angle = np.concatenate(a_all)
    order = np.lexsort((-force, idx))
    idx, force, angle = idx[order], force[order], angle[order]
    first = np.concatenate([[True], idx[1:] != idx[:-1]])
    starts = np.flatnonzero(first)
    total = np.add.reduceat(force, starts)
    return idx[starts], total, angle[starts]


def run_chain_world(geom: IntruderGeometry, traj, packing: Packing, params: WorldParameters,
                    m_per_px: float, surface_row: float, grain_diameter_m: float,
                    rng: np.random.Generator, com_impact_px) -> list[FrameLoads]:
    """The loads of every frame of a trajectory, without rendering (tests, benchmarks).

    Parameters
    ----------
    geom : IntruderGeometry
    traj : Trajectory
        From :func:`photoimpact.synth.dynamics.simulate`.
    packing : Packing
    params : WorldParameters
    m_per_px, surface_row, grain_diameter_m : float
    rng : numpy.random.Generator
    com_impact_px : array_like, shape (2,)
        Centre of mass at impact (u, r) [px].

    Returns
    -------
    list of FrameLoads
    """
    world = ChainWorld(geom, traj.law, packing, params, m_per_px, surface_row,
                       grain_diameter_m, rng)
    fr = traj.frames()
    com0 = np.asarray(com_impact_px, float)
    body = geom.outline_body / m_per_px
    out = []
    for k in range(traj.n_frames):
        com = com0 + np.array([fr["x_m"][k], fr["z_m"][k]]) / m_per_px
        outline = body @ rotation_matrix(fr["theta_rad"][k]).T + com
        out.append(world.step(com, fr["theta_rad"][k], fr["z_m"][k], fr["vz_m_s"][k], outline))
    return out

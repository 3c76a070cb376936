"""Collisions of the intruder with grain clusters, and the force chains they load.

This is the collisional model (Clark, Petersen & Behringer, Sec. II) made literal,
and unbiased by construction: at every frame, whatever the depth, speed, tilt or
frame rate, the *expected* collision force per unit length of a submerged leading
side is exactly ``B0 v^2 cos^2(phi) S(z)`` and the expected tip force exactly
``h_tip v^2 S(z)``, ``S(z) = h(z) / h_sub(z)`` the impact transient of the force
law (:class:`~photoimpact.synth.dynamics.ForceLaw`, 1 once it has decayed). The
upright intruder's expected ``F_z`` is therefore the dynamics' drag ``h(z) v^2``.

**Collisions on the sides.** The collision surface (``IntruderGeometry.surface``,
fine segments of the sharp sides and the tail walls, which lead when the
intruder is tilted) is *eligible* where it leads (``cos(phi) > 0``) and its
segment midpoint is inside the bed. Each segment keeps its normal advance
``A = integral cos(phi) d(travel)`` (travel: the depth advance of the intruder).
Collisions arrive on eligible segments as a Poisson process of density
``beta / (gamma d^2)`` per unit length and unit normal advance (the paper's
``dn = beta dl / d`` active collisions per length), each lives while its segment
advances ``gamma d`` along its normal (``gamma d / (v cos(phi))`` in time), and
pushes along the segment's inward normal with ``(B0 d / beta) cos^2(phi) v^2 S(z)``
times a gamma-distributed strength (mean 1) times a half-sine of its progress
(mean 1 over the lifetime): chains appear, brighten and fade. Expected force per
length: ``beta / (gamma d^2) * gamma d * B0 d / beta * cos^2(phi) = B0 cos^2(phi)``,
with ``phi`` the *current* angle.

The bookkeeping that makes this exact at frame instants:

* Only births that are still alive at the frame are drawn: for an eligible
  segment, births cover the last ``gamma d`` of its normal advance that has not
  been covered yet. A segment that has just become eligible (the nose entering
  the bed, a tail wall starting to lead) therefore starts with the stationary
  population of collisions already under way (ages uniform over the lifetime),
  so the force per length is right from the first frame - no lag of half a
  lifetime while the nose enters, and no missing collisions in the first
  ``gamma d`` of the tip's travel. Pulses shorter than a frame are sampled at
  the frame instant like any other (the truth is instantaneous).
* A collision whose segment stops being eligible (it no longer leads) ends, and
  the segment's history starts afresh.
* Placement, strength and timing come from their own random stream, the chains
  from another: the truth forces do not depend on the packing at all.

**The tip** of a pointed nose has its own collisions, ``n_tip`` active on average,
each with mean force ``h_tip v^2 S(z) / n_tip`` (vertical, as the model takes it),
living while the intruder advances ``gamma d``, drawn in the same way (the tip is
in the bed once ``z > 0``, as for the dynamics' ``h(z)``). They press on the
rounded tip's arc within ``TIP_FAN_FRACTION`` of its half-angle (a sharp tip: at
the apex, along the axis).

**What the intruder feels and what the camera sees.** Each collision loads a
**chain** of real grains of the packing: it starts at the visible grain touching
the surface at the contact point (a random point of the segment; on the part of
a sharp side that the rounded tip cuts off, the tangent point of the arc) and
walks over the contact graph away from the intruder, at each step choosing among
the neighbours within ``arccos(chain_min_cos)`` of the inward direction with
probability ``exp(kappa cos)``, for a geometric number of grains of mean
``chain_mean_length`` (shorter where the packing gives no way on). Every grain of
the chain carries the collision force (times ``chain_force_decay`` per step) as a
diametral load along the chain. Grains whose centre lies inside the intruder are
displaced by it: they are neither drawn nor loaded; a chain whose grains get
covered keeps the others, and one covered entirely starts again from the grains
now at its contact point. The truth forces (``F_left_N``, ``F_z_N``, ...) are
what the intruder feels: *every* active collision, also one whose chain cannot
be drawn (no visible grain at its contact: below the frame's bottom, beyond its
sides, in a gap of the packing; it tries again every frame). Its force is
reported separately (``FrameLoads.F_z_unseen_N``): the photoelastic signal is
only what can be seen, which inside the field of view is all but a fraction of a
per cent of it.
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
#: Section code of tip collisions (the geometry's sections are >= 0).
TIP = -1
#: Segments leading at a grazing angle, ``cos(phi)`` below this, take no collisions:
#: their force per length ``B0 v^2 cos^2(phi)`` is below 1e-6 of a head-on one, but
#: each would hold ``beta / d`` per length of long-lived chains (an upright
#: intruder's tail walls).
COS_PHI_MIN = 1.0e-3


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
        Mean length [grains] of the visible chains of the nose's active collisions
        (NaN when there is none).
    n_chains : int
        Visible chains of the nose's active collisions carrying a non-zero force.
    F_z_unseen_N : float
        The part of ``F_z_N`` carried by collisions whose chain cannot be drawn
        (no visible grain at the contact); the camera cannot see it.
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
    F_z_unseen_N: float = 0.0


def lifetime_shape(progress):
    """Force profile of a collision over its lifetime (half-sine of mean 1 on [0, 1])."""
    p = np.clip(progress, 0.0, 1.0)
    return 0.5 * math.pi * np.sin(math.pi * p)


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


def walk_chain(packing: Packing, start: int, axis, n_grains: int, hidden: np.ndarray,
               min_cos: float, kappa: float, uniforms: np.ndarray):
    """A chain of grains in contact from a given grain along an axis (the bed's walk).

    The same walk and load axes as the impact's chains (:func:`_chain_kernel`),
    started at ``start`` as if pushed from a contact one grain diameter behind it
    along ``-axis`` (the centre of a previous grain), so that the first grain is
    loaded along the chain like a grain inside a longer one.

    Parameters
    ----------
    packing : Packing
    start : int
        First grain.
    axis : array_like, shape (2,)
        Unit direction of the walk (u, r).
    n_grains : int
        Grains wanted (fewer when the packing gives no way on).
    hidden : ndarray of bool
        Grains that may not be used.
    min_cos, kappa : float
        Neighbours within ``arccos(min_cos)`` of the axis, weighted ``exp(kappa cos)``.
    uniforms : ndarray, shape (n_grains,)
        Uniform random numbers of the choices.

    Returns
    -------
    grains : ndarray of int
    angles : ndarray
        Load axes [rad] in [0, pi).
    """
    axis = np.asarray(axis, float)
    c = packing.centers_px[int(start)]
    r = float(packing.radii_px[int(start)])
    back = c - 2.0 * r * axis
    grains, angles, n = _chain_kernel(
        packing.contact_indptr, packing.contact_indices, packing.centers_px, hidden,
        np.array([int(start)], np.int64), float(back[0]), float(back[1]), float(axis[0]),
        float(axis[1]), 2.0 * r + 1.0, int(n_grains), np.ascontiguousarray(uniforms, float),
        float(min_cos), float(kappa))
    return grains[:n].copy(), angles[:n].copy()


class ChainWorld:
    """Collisions and force chains along one trajectory, frame after frame.

    The active collisions are held as parallel arrays (one entry per collision):
    ``seg`` (segment of the collision surface, or :data:`TIP`), ``birth`` (the
    segment's normal advance, or the tip's travel, at arrival [m]), ``strength``
    (mean 1), ``contact_body``/``normal_body`` (contact point relative to the COM
    and outward normal, body frame) and ``chains`` (grains and load axes, or
    ``None`` while no chain can be drawn).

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
        Seeds the two streams (collisions, chains).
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
        seeds = rng.integers(0, 2 ** 63 - 1, size=2)
        self.rng = np.random.default_rng(int(seeds[0]))          # collisions
        self.chain_rng = np.random.default_rng(int(seeds[1]))    # chains
        self.travel_m = 0.0
        self.tree = cKDTree(packing.centers_px) if len(packing) else None
        self.r_min = float(packing.radii_px.min()) if len(packing) else 1.0
        self.r_max = float(packing.radii_px.max()) if len(packing) else 1.0
        it = geom.intruder
        self.rounded = geom.has_tip and (it.tip_radius_m or 0.0) > 0
        # the collision surface in the body frame (zero tilt), every segment
        surf = geom.surface(0.0, leading_only=False)
        self.seg_mid = surf.midpoints.copy()
        self.seg_normal = surf.normals.copy()
        self.seg_len = surf.lengths_m.copy()
        self.seg_section = surf.section.astype(np.int64)
        self.seg_tangent = np.stack([-self.seg_normal[:, 1], self.seg_normal[:, 0]], axis=1)
        if self.rounded:
            s, r = it.slope, it.tip_radius_m
            self.cut_m = r * s                               # apex to tangent point
            self.arc_centre_body = geom.tip_body - np.array([0.0, r])
            self.tip_radius_m = r
            self.tip_half_angle = math.atan(s)
        self.advance = np.zeros(len(self.seg_len))           # normal advance A [m]
        self.covered = np.full(len(self.seg_len), -np.inf)   # births drawn up to this A
        self.tip_covered = -math.inf
        p = params
        self.life_m = p.collision_gamma * self.d
        self.side_density = p.collisions_per_diameter / (p.collision_gamma * self.d ** 2)
        self.side_unit = p.b0_kg_m2 * self.d / p.collisions_per_diameter
        self.tip_rate = p.tip_active_collisions / (p.collision_gamma * self.d)
        self.tip_unit = law.h_tip / p.tip_active_collisions
        self.seg = np.zeros(0, np.int64)
        self.birth = np.zeros(0)
        self.strength = np.zeros(0)
        self.contact_body = np.zeros((0, 2))
        self.normal_body = np.zeros((0, 2))
        self.chains: list = []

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
        target = int(self.chain_rng.geometric(1.0 / p.chain_mean_length))
        uniforms = self.chain_rng.random(target)
        grains, angles, n = _chain_kernel(
            self.packing.contact_indptr, self.packing.contact_indices,
            self.packing.centers_px, hidden, cand, float(contact_px[0]), float(contact_px[1]),
            float(normal[0]), float(normal[1]), FIRST_GRAIN_REACH_RADII * self.r_max,
            target, uniforms, float(p.chain_min_cos), float(p.chain_direction_kappa))
        if n == 0:
            return None
        return grains[:n].copy(), angles[:n].copy()

    def _side_contacts(self, picks: np.ndarray) -> np.ndarray:
        """Contact points (body frame) of new side collisions: uniform along the segment.

        On the part of a sharp side that the rounded tip cuts off, the contact moves
        to the arc's tangent point (same normal).
        """
        offset = (self.rng.random(len(picks)) - 0.5) * self.seg_len[picks]
        contact = self.seg_mid[picks] + offset[:, None] * self.seg_tangent[picks]
        if self.rounded and len(picks):
            apex = self.geom.apex_body
            rel = contact - apex
            dist = np.hypot(rel[:, 0], rel[:, 1])
            cut = (dist < self.cut_m) & (self.seg_section[picks] != SECTION_TAIL)
            if np.any(cut):
                contact[cut] = apex + rel[cut] / np.maximum(dist[cut], 1e-12)[:, None] \
                    * self.cut_m
        return contact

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
        d_travel = max(0.0, travel - self.travel_m)
        self.travel_m += d_travel
        in_bed = self.travel_m > 0.0
        rot = rotation_matrix(theta_rad)
        normal_w = self.seg_normal @ rot.T
        cos_phi = normal_w[:, 1]                       # motion straight down: n . (0, 1)
        self.advance += np.maximum(cos_phi, 0.0) * d_travel
        depth_px = com_px[1] + (self.seg_mid @ rot.T)[:, 1] / self.mpp
        eligible = (cos_phi > COS_PHI_MIN) & (depth_px >= self.surface_row) & in_bed
        self.covered[~eligible] = -np.inf              # a segment that stops leading ends
        tip_in = in_bed and self.tip_unit > 0
        if not tip_in:
            self.tip_covered = -math.inf

        # the collisions that go on: alive and on an eligible surface
        if len(self.seg):
            side = self.seg >= 0
            s_idx = np.where(side, self.seg, 0)
            age = np.where(side, self.advance[s_idx], self.travel_m) - self.birth
            keep = (age < self.life_m) & np.where(side, eligible[s_idx], tip_in)
            if not np.all(keep):
                self._select(keep)
        self._arrivals(eligible, tip_in)

        # chains: covered grains drop out, chainless collisions try (again)
        if self.tree is not None and self.chains:
            contact_px = com_px + (self.contact_body @ rot.T) / self.mpp
            normal_px = self.normal_body @ rot.T
            for i, chain in enumerate(self.chains):
                if chain is not None:
                    visible = ~hidden[chain[0]]
                    if not np.all(visible):
                        chain = ((chain[0][visible], chain[1][visible]) if np.any(visible)
                                 else None)
                if chain is None:
                    chain = self._chain(contact_px[i], normal_px[i], hidden)
                self.chains[i] = chain

        # forces: unit x strength x lifetime profile x v^2 S(z)
        v2 = max(0.0, float(vz_m_s)) ** 2
        scale = self.law.scale(travel) * v2 if in_bed else 0.0
        side = self.seg >= 0
        s_idx = np.where(side, self.seg, 0)
        age = np.where(side, self.advance[s_idx], self.travel_m) - self.birth
        cos_now = np.where(side, cos_phi[s_idx], 1.0)
        unit = np.where(side, self.side_unit * cos_now ** 2, self.tip_unit)
        force = unit * self.strength * lifetime_shape(age / self.life_m) * scale
        section = np.where(side, self.seg_section[s_idx], TIP)
        nose = section != SECTION_TAIL
        up = np.where(side, cos_now, 1.0)            # tip: vertical, as the model takes it
        seen = np.array([c is not None for c in self.chains], bool)
        f_z = float(np.sum((force * up)[nose]))
        f_unseen = float(np.sum((force * up)[nose & ~seen]))
        shown = np.flatnonzero(seen & (force > 0))
        lengths = [len(self.chains[i][0]) for i in shown if nose[i]]
        idx_all, f_all, a_all = [], [], []
        decay_factor = self.params.chain_force_decay
        for i in shown:
            grains, angles = self.chains[i]
            idx_all.append(grains)
            f_all.append(force[i] * decay_factor ** np.arange(len(grains)))
            a_all.append(angles)
        grain_idx, force_N, angle = _merge(idx_all, f_all, a_all)
        return FrameLoads(grain_idx, force_N, angle,
                          float(np.sum(force[section == SECTION_LEFT])),
                          float(np.sum(force[section == SECTION_RIGHT])),
                          float(np.sum(force[section == TIP])), f_z,
                          float(np.sum(force[section == SECTION_TAIL])),
                          float(np.mean(lengths)) if lengths else math.nan, len(lengths),
                          f_unseen)

    def _select(self, keep: np.ndarray) -> None:
        """Keep only the collisions where ``keep`` is true."""
        self.seg = self.seg[keep]
        self.birth = self.birth[keep]
        self.strength = self.strength[keep]
        self.contact_body = self.contact_body[keep]
        self.normal_body = self.normal_body[keep]
        self.chains = [c for c, k in zip(self.chains, keep) if k]

    def _arrivals(self, eligible: np.ndarray, tip_in: bool) -> None:
        """Draw the collisions that arrived since the last frame and are still alive.

        For each eligible segment, births cover its normal advance from where they
        were last drawn (at most ``gamma d`` back: older ones have ended) to now;
        the tip likewise in travel.
        """
        p, rng = self.params, self.rng
        new_seg, new_birth, new_contact, new_normal = [], [], [], []
        lo = np.maximum(self.covered, self.advance - self.life_m)
        span = np.where(eligible, self.advance - lo, 0.0)
        weight = self.side_density * self.seg_len * span
        total = float(weight.sum())
        self.covered[eligible] = self.advance[eligible]
        if total > 0:
            n_new = rng.poisson(total)
            if n_new:
                # inverse-cdf picks among the segments with births (the clip guards
                # the float edge u * cdf[-1] == cdf[-1])
                open_ = np.flatnonzero(weight > 0)
                cdf = np.cumsum(weight[open_])
                picks = open_[np.minimum(np.searchsorted(cdf, rng.random(n_new) * cdf[-1],
                                                         side="right"), len(open_) - 1)]
                new_seg.append(picks)
                new_birth.append(lo[picks] + rng.random(n_new) * span[picks])
                new_contact.append(self._side_contacts(picks))
                new_normal.append(self.seg_normal[picks])
        if tip_in:
            t_lo = max(self.tip_covered, self.travel_m - self.life_m)
            t_span = self.travel_m - t_lo
            self.tip_covered = self.travel_m
            n_tip = rng.poisson(self.tip_rate * t_span) if t_span > 0 else 0
            if n_tip:
                if self.rounded:
                    psi = (2 * rng.random(n_tip) - 1) * TIP_FAN_FRACTION * self.tip_half_angle
                    n_body = np.stack([np.sin(psi), np.cos(psi)], axis=1)
                    contact = self.arc_centre_body + self.tip_radius_m * n_body
                else:
                    # a sharp tip (radius 0): collisions at the apex, along the axis
                    n_body = np.tile([0.0, 1.0], (n_tip, 1))
                    contact = np.tile(self.geom.apex_body, (n_tip, 1))
                new_seg.append(np.full(n_tip, TIP, np.int64))
                new_birth.append(t_lo + rng.random(n_tip) * t_span)
                new_contact.append(contact)
                new_normal.append(n_body)
        if not new_seg:
            return
        seg = np.concatenate(new_seg)
        strength = rng.gamma(p.collision_strength_shape, 1.0 / p.collision_strength_shape,
                             len(seg))
        self.seg = np.concatenate([self.seg, seg])
        self.birth = np.concatenate([self.birth] + new_birth)
        self.strength = np.concatenate([self.strength, strength])
        self.contact_body = np.concatenate([self.contact_body] + new_contact)
        self.normal_body = np.concatenate([self.normal_body] + new_normal)
        self.chains.extend([None] * len(seg))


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

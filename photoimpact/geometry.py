"""Intruder geometry: the one outline that the model, the renderer and the regions share.

Coordinates follow SPEC.md: ``x`` horizontal (+ right), ``z`` depth (+ down), in
metres. The *body frame* has its origin at the centre of mass and the symmetry
axis along +z (nose down). A tilt ``theta`` (radians) rotates the body so that
the nose tip moves to +x for ``theta > 0``::

    x_world = x cos(theta) + z sin(theta)
    z_world = -x sin(theta) + z cos(theta)

Two descriptions of the boundary are kept:

* the **outline**: the real shape, with the rounded tip of a triangle, as a
  closed polygon; it gives the area, centre of mass and moment of inertia, and
  it is what the renderer draws and the tracker fits;
* the **collision surface**: the boundary as the collisional model sees it
  (Clark, Petersen & Behringer, Sec. II): a triangle's sides run straight to the
  sharp apex, so that their shape factor is exactly ``W / (1 + s^2)``, and the
  rounded tip is a separate *tip* that carries the tip law instead.

Examples
--------
>>> from photoimpact.scene import Intruder
>>> g = IntruderGeometry(Intruder("triangle", 0.0965, 0.0107, 0.219, slope=1.0,
...                               tip_radius_m=0.0015))
>>> round(g.tail_length_m, 4)
0.0868
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from functools import cached_property

import numpy as np

from .scene import Intruder

#: Section codes of boundary segments.
SECTION_TAIL = 0
SECTION_LEFT = 1
SECTION_RIGHT = 2
SECTION_TIP = 3
SECTION_NAMES = {SECTION_TAIL: "tail", SECTION_LEFT: "left", SECTION_RIGHT: "right",
                 SECTION_TIP: "tip"}

#: Default longest boundary segment [m]: 0.1 mm, far below a pixel (0.5 mm) and a grain.
DEFAULT_MAX_SEGMENT_M = 1.0e-4
#: The drawn ellipse outline uses chords this many times ``max_segment_m``.
OUTLINE_CHORD_FACTOR = 4
#: Segments on the rounded tip's arc.
TIP_ARC_SEGMENTS = 48


class GeometryError(ValueError):
    """An intruder that cannot be built (e.g. a tip radius too large for its nose)."""


def nose_height_m(intruder: Intruder) -> float:
    """Height of the sharp nose below the nose-tail junction [m] (``s W / 2`` or ``L``)."""
    if intruder.shape == "triangle":
        return intruder.slope * intruder.width_m / 2.0
    return float(intruder.nose_length_m)


def nose_area_m2(intruder: Intruder) -> float:
    """Area of the nose [m^2], with the triangle's rounded tip cut off exactly.

    Rounding the apex of a triangle of slope ``s`` with an inscribed arc of
    radius ``r`` removes ``r^2 (s - arctan s)``.
    """
    w = intruder.width_m
    if intruder.shape == "triangle":
        s, r = intruder.slope, intruder.tip_radius_m or 0.0
        return s * w * w / 4.0 - r * r * (s - math.atan(s))
    return math.pi * (w / 2.0) * intruder.nose_length_m / 2.0


def tail_length_m(intruder: Intruder) -> float:
    """Length of the rectangular tail [m] that makes the total area ``area_m2``.

    Negative when the area is too small for the nose (the scene rejects that).

    Raises
    ------
    GeometryError
        When a triangle's tip radius does not fit on its sides.
    """
    if intruder.shape == "triangle":
        s, r, w = intruder.slope, intruder.tip_radius_m or 0.0, intruder.width_m
        side = (w / 2.0) * math.sqrt(1.0 + s * s)
        if s > 0 and r * s >= side:
            raise GeometryError(f"tip_radius_m: {r:g} m does not fit on a nose of slope {s:g}")
    return (intruder.area_m2 - nose_area_m2(intruder)) / intruder.width_m


def rotation_matrix(theta_rad: float) -> np.ndarray:
    """Matrix taking body (x, z) to world (x, z) for a tilt ``theta_rad`` (SPEC sign)."""
    c, s = math.cos(theta_rad), math.sin(theta_rad)
    return np.array([[c, s], [-s, c]])


def _subdivide(a: np.ndarray, b: np.ndarray, max_seg: float) -> np.ndarray:
    """Points from ``a`` (included) towards ``b`` (excluded), spacing <= ``max_seg``."""
    n = max(1, int(math.ceil(np.hypot(*(b - a)) / max_seg)))
    t = np.arange(n)[:, None] / n
    return a + t * (b - a)


@dataclass(frozen=True)
class Surface:
    """Boundary segments of an intruder at some tilt, relative to its centre of mass.

    Attributes
    ----------
    midpoints : ndarray, shape (M, 2)
        Segment midpoints (x, z) [m], world orientation, origin at the COM.
    normals : ndarray, shape (M, 2)
        Outward unit normals, world orientation.
    lengths_m : ndarray, shape (M,)
        Segment lengths [m].
    section : ndarray of int, shape (M,)
        Section code of each segment (``SECTION_*``).
    cos_phi : ndarray, shape (M,)
        Cosine of the angle between the direction of motion and the outward
        normal; positive on the leading surface.
    """

    midpoints: np.ndarray
    normals: np.ndarray
    lengths_m: np.ndarray
    section: np.ndarray
    cos_phi: np.ndarray

    def select(self, mask: np.ndarray) -> "Surface":
        """The segments where ``mask`` is true."""
        return Surface(self.midpoints[mask], self.normals[mask], self.lengths_m[mask],
                       self.section[mask], self.cos_phi[mask])


def _segments(points: np.ndarray, closed: bool) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Midpoints, outward normals and lengths of a polyline oriented with outside on the left
    of ``(-t_z, t_x)``."""
    a = points
    b = np.roll(points, -1, axis=0) if closed else points[1:]
    if not closed:
        a = points[:-1]
    t = b - a
    length = np.hypot(t[:, 0], t[:, 1])
    normal = np.stack([-t[:, 1], t[:, 0]], axis=1) / length[:, None]
    return 0.5 * (a + b), normal, length


class IntruderGeometry:
    """Outline, mass properties and collision surface of one intruder.

    Parameters
    ----------
    intruder : Intruder
        The scene's ``[intruder]`` table.
    max_segment_m : float
        Longest boundary segment [m] of the discretised outline.

    Attributes
    ----------
    width_m, mass_kg, area_m2 : float
        As in the scene.
    tail_length_m : float
        Length of the rectangular tail [m].
    nose_height_m : float
        Height of the sharp nose (apex or ellipse pole) below the junction [m].
    """

    def __init__(self, intruder: Intruder, max_segment_m: float = DEFAULT_MAX_SEGMENT_M):
        self.intruder = intruder
        self.width_m = float(intruder.width_m)
        self.mass_kg = float(intruder.mass_kg)
        self.area_m2 = float(intruder.area_m2)
        self.max_segment_m = float(max_segment_m)
        self.tail_length_m = tail_length_m(intruder)
        if self.tail_length_m <= 0:
            raise GeometryError(f"area_m2: {self.area_m2:g} m^2 is too small for the nose")
        self.nose_height_m = nose_height_m(intruder)
        self.has_tip = intruder.has_tip
        jx, jz = self._junction_frame_outline()
        self._outline_j = jx  # closed polygon, junction frame (origin at junction centre)
        self._outline_sec = jz
        area, cx, cz, i_origin = _polygon_mass_properties(self._outline_j)
        self.polygon_area_m2 = area
        self._com_j = np.array([cx, cz])
        #: Paper's z_cm: distance from the nose-tail junction to the COM, positive into the nose.
        self.z_cm_m = cz
        density = self.mass_kg / area
        self.moment_of_inertia_kg_m2 = density * (i_origin - area * (cx * cx + cz * cz))

    # ------------------------------------------------------------------ building
    def _junction_frame_outline(self) -> tuple[np.ndarray, np.ndarray]:
        """Closed polygon in the junction frame and the section code of each segment.

        Order: left junction, along the nose to the right junction, up the right
        tail wall, across the top, down the left wall (outside on the left of
        ``(-t_z, t_x)``, i.e. the outward normal of the nose points down).
        """
        w2, lt, ms = self.width_m / 2.0, self.tail_length_m, self.max_segment_m
        it = self.intruder
        pts: list[np.ndarray] = []
        sec: list[np.ndarray] = []
        if it.shape == "triangle" and it.slope > 0:
            s, r = it.slope, it.tip_radius_m or 0.0
            h = self.nose_height_m
            q = math.sqrt(1.0 + s * s)
            apex = np.array([0.0, h])
            left_j, right_j = np.array([-w2, 0.0]), np.array([w2, 0.0])
            if r > 0:
                t_left = apex + r * s * np.array([-1.0, -s]) / q
                t_right = apex + r * s * np.array([1.0, -s]) / q
                centre = np.array([0.0, h - r * q])
                psi = np.linspace(-math.atan(s), math.atan(s), TIP_ARC_SEGMENTS + 1)
                arc = centre + r * np.stack([np.sin(psi), np.cos(psi)], axis=1)
            else:
                t_left = t_right = apex
                arc = np.empty((0, 2))
            # straight edges keep only their end points (a light polygon to draw and fit)
            pts.append(left_j[None]); sec.append(np.array([SECTION_LEFT]))
            if r > 0:
                pts.append(t_left[None]); sec.append(np.array([SECTION_TIP]))
                pts.append(arc[1:]); sec.append(np.full(len(arc) - 1, SECTION_TIP))
            pts.append(t_right[None]); sec.append(np.array([SECTION_RIGHT]))
        elif it.shape == "triangle":  # s = 0: a flat bottom, split at the axis
            pts.append(np.array([[-w2, 0.0], [0.0, 0.0]]))
            sec.append(np.array([SECTION_LEFT, SECTION_RIGHT]))
        else:
            length = self.nose_height_m
            # arc length of a quarter ellipse (Ramanujan) sets the number of points
            a, b = w2, length
            perim = math.pi * (3 * (a + b) - math.sqrt((3 * a + b) * (a + 3 * b))) / 2
            # the drawn outline needs no 0.1 mm chords: 4x coarser still has a sagitta
            # far below 1e-3 px; the collision surface keeps the fine spacing
            n = max(256, int(math.ceil(perim / (OUTLINE_CHORD_FACTOR * ms))))
            t = np.linspace(0.0, math.pi, n + 1)[:-1]
            p = np.stack([-w2 * np.cos(t), length * np.sin(t)], axis=1)
            mid_x = -w2 * np.cos(t + 0.5 * math.pi / n)
            pts.append(p); sec.append(np.where(mid_x < 0, SECTION_LEFT, SECTION_RIGHT))
        pts.append(np.array([[w2, 0.0], [w2, -lt], [-w2, -lt]]))
        sec.append(np.full(3, SECTION_TAIL))
        return np.concatenate(pts), np.concatenate(sec)

    # ------------------------------------------------------------------ body frame
    @cached_property
    def outline_body(self) -> np.ndarray:
        """Closed outline polygon in the body frame (origin at the COM), shape (N, 2) [m]."""
        return self._outline_j - self._com_j

    @property
    def outline_section(self) -> np.ndarray:
        """Section code of outline segment i (from vertex i to vertex i+1)."""
        return self._outline_sec

    @cached_property
    def tip_body(self) -> np.ndarray:
        """Lowest point of the real nose at zero tilt, body frame [m]."""
        it = self.intruder
        if it.shape == "triangle" and it.slope > 0:
            s, r = it.slope, it.tip_radius_m or 0.0
            z = self.nose_height_m - r * math.sqrt(1 + s * s) + r
        else:
            z = self.nose_height_m
        return np.array([0.0, z]) - self._com_j

    @cached_property
    def apex_body(self) -> np.ndarray:
        """Sharp apex (or ellipse pole, or centre of a flat bottom), body frame [m]."""
        return np.array([0.0, self.nose_height_m]) - self._com_j

    @cached_property
    def junction_body(self) -> np.ndarray:
        """Centre of the nose-tail junction, body frame [m]."""
        return -self._com_j

    @cached_property
    def _collision_body(self) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """Collision surface in the body frame: midpoints, normals, lengths, sections.

        The nose as the model sees it (sharp triangle sides, or the ellipse), plus
        the tail walls, which can lead when the intruder is tilted.
        """
        w2, ms = self.width_m / 2.0, self.max_segment_m
        it = self.intruder
        if it.shape == "triangle" and it.slope > 0:
            apex = np.array([0.0, self.nose_height_m])
            left = np.concatenate([_subdivide(np.array([-w2, 0.0]), apex, ms), apex[None]])
            right = np.concatenate([_subdivide(apex, np.array([w2, 0.0]), ms), [[w2, 0.0]]])
            parts = [(left, SECTION_LEFT), (right, SECTION_RIGHT)]
        else:
            outline = self._outline_j
            nose = self._outline_sec != SECTION_TAIL
            idx = np.flatnonzero(nose)
            poly = np.concatenate([outline[idx], outline[(idx[-1] + 1) % len(outline)][None]])
            mids, nrm, lng = _segments(poly, closed=False)
            sec = self._outline_sec[idx]
            parts = [(None, (mids, nrm, lng, sec))]
        lt = self.tail_length_m
        walls = [(np.array([[w2, 0.0], [w2, -lt]]), SECTION_TAIL),
                 (np.array([[-w2, -lt], [-w2, 0.0]]), SECTION_TAIL)]
        mids, nrms, lens, secs = [], [], [], []
        for poly, code in parts + walls:
            if poly is None:
                m, n, l, s_ = code
            else:
                poly = np.concatenate([_subdivide(poly[i], poly[i + 1], ms)
                                       for i in range(len(poly) - 1)] + [poly[-1:]])
                m, n, l = _segments(poly, closed=False)
                s_ = np.full(len(m), code)
            mids.append(m); nrms.append(n); lens.append(l); secs.append(s_)
        return (np.concatenate(mids) - self._com_j, np.concatenate(nrms),
                np.concatenate(lens), np.concatenate(secs))

    # ------------------------------------------------------------------ world frame
    def outline(self, theta_rad: float = 0.0, com_xz=(0.0, 0.0)) -> np.ndarray:
        """Closed outline polygon at tilt ``theta_rad`` with the COM at ``com_xz`` [m].

        Parameters
        ----------
        theta_rad : float
            Tilt of the symmetry axis from vertical (SPEC sign).
        com_xz : array_like, shape (2,)
            Position (x, z) of the centre of mass [m] (or pixels: the map is linear).

        Returns
        -------
        ndarray, shape (N, 2)
        """
        return self.outline_body @ rotation_matrix(theta_rad).T + np.asarray(com_xz, float)

    def tip_point(self, theta_rad: float = 0.0, com_xz=(0.0, 0.0)) -> np.ndarray:
        """World position of the nose's lowest point at zero tilt (the tip) [m]."""
        return rotation_matrix(theta_rad) @ self.tip_body + np.asarray(com_xz, float)

    def lowest_depth_m(self, theta_rad: float = 0.0) -> float:
        """Depth of the outline's lowest point below the COM at tilt ``theta_rad`` [m]."""
        r = rotation_matrix(theta_rad)
        return float(np.max(self.outline_body @ r[1]))

    def surface(self, theta_rad: float = 0.0, direction=(0.0, 1.0), *,
                leading_only: bool = True) -> Surface:
        """Collision surface at tilt ``theta_rad`` for motion along ``direction``.

        Parameters
        ----------
        theta_rad : float
            Tilt (SPEC sign).
        direction : array_like, shape (2,)
            Direction of motion (x, z); default straight down.
        leading_only : bool
            Keep only segments facing the motion (``cos_phi > 0``).

        Returns
        -------
        Surface
            Midpoints relative to the COM, in world orientation.
        """
        d = np.asarray(direction, float)
        d = d / np.hypot(*d)
        mids, nrm, lng, sec = self._collision_body
        r = rotation_matrix(theta_rad)
        mids_w, nrm_w = mids @ r.T, nrm @ r.T
        surf = Surface(mids_w, nrm_w, lng, sec, nrm_w @ d)
        return surf.select(surf.cos_phi > 0) if leading_only else surf


def _polygon_mass_properties(p: np.ndarray) -> tuple[float, float, float, float]:
    """Area, centroid (x, z) and polar second moment about the origin of a polygon.

    Standard shoelace formulas; the sign of the orientation is taken care of.
    """
    x, z = p[:, 0], p[:, 1]
    x1, z1 = np.roll(x, -1), np.roll(z, -1)
    cross = x * z1 - x1 * z
    a2 = cross.sum()
    area = 0.5 * a2
    cx = ((x + x1) * cross).sum() / (3.0 * a2)
    cz = ((z + z1) * cross).sum() / (3.0 * a2)
    j = ((x * x + x * x1 + x1 * x1 + z * z + z * z1 + z1 * z1) * cross).sum() / 12.0
    sign = 1.0 if area > 0 else -1.0
    return abs(area), cx, cz, sign * j

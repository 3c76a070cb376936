"""Intruder geometry: mass properties against the paper's closed forms, outline, tip, normals."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from matplotlib.path import Path as PolygonPath

from photoimpact.geometry import (SECTION_TAIL, IntruderGeometry, nose_area_m2,
                                  rotation_matrix)
from photoimpact.model import shape_factor, torque_integral_J
from photoimpact.scene import Intruder

PAPER_SLOPES = (0.0, 0.5, 1.0, 1.5, 2.0, 2.5, 3.0)


def paper_z_cm(s, w, a):
    """Clark et al. Eq. (z-and-I-eqns): junction -> COM distance, + into the nose [m]."""
    return s * s * w ** 3 / (96 * a) + s * w / 4 - a / (2 * w)


def paper_i_mom(s, w, a, m):
    """Clark et al. Eq. (z-and-I-eqns) (an area moment, m^4) times the density m/A [kg m^2]."""
    area_moment = (a ** 3 / (12 * w * w) + a * w * w / 12 - s * w ** 4 / 96
                   + s * s * a * w * w / 96 - s ** 4 * w ** 6 / (9216 * a))
    return area_moment * m / a


@pytest.mark.parametrize("s", PAPER_SLOPES)
def test_sharp_triangle_matches_paper_closed_forms(paper_triangle, s):
    g = paper_triangle(s, tip_radius_m=0.0)
    w, a, m = g.width_m, g.area_m2, g.mass_kg
    assert g.polygon_area_m2 == pytest.approx(a, rel=1e-12)
    assert g.z_cm_m == pytest.approx(paper_z_cm(s, w, a), rel=1e-9, abs=1e-12)
    assert g.moment_of_inertia_kg_m2 == pytest.approx(paper_i_mom(s, w, a, m), rel=1e-9)


@pytest.mark.parametrize("s", PAPER_SLOPES)
def test_rounded_triangle_near_paper_closed_forms(paper_triangle, s):
    # The paper's formulas ignore the 1.5 mm rounding of the tip; the rounded intruder
    # (same A, so a slightly longer tail) differs by < 1e-3 W in z_cm (z_cm crosses 0
    # near s = 2.2, so a relative tolerance is meaningless there) and by up to
    # 1.4e-3 in I_mom (s = 3: the cut-off apex sliver sits 0.12 m from the COM).
    g = paper_triangle(s)
    w, a, m = g.width_m, g.area_m2, g.mass_kg
    assert g.polygon_area_m2 == pytest.approx(a, rel=2e-7)     # 48-chord arc
    assert abs(g.z_cm_m - paper_z_cm(s, w, a)) < 1e-3 * w
    assert g.moment_of_inertia_kg_m2 == pytest.approx(paper_i_mom(s, w, a, m), rel=2e-3)
    if s <= 1.5:
        assert g.moment_of_inertia_kg_m2 == pytest.approx(paper_i_mom(s, w, a, m), rel=1e-3)


def _triangle_props(p1, p2, p3):
    """Area, first moments (Sx, Sz) and polar moment about the origin of a triangle."""
    p1, p2, p3 = map(np.asarray, (p1, p2, p3))
    area = 0.5 * abs((p2 - p1)[0] * (p3 - p1)[1] - (p2 - p1)[1] * (p3 - p1)[0])
    first = area * (p1 + p2 + p3) / 3
    polar = area / 6 * (p1 @ p1 + p2 @ p2 + p3 @ p3 + p1 @ p2 + p2 @ p3 + p3 @ p1)
    return np.array([area, first[0], first[1], polar])


@pytest.mark.parametrize("s", [0.5, 1.0, 2.0, 3.0])
def test_rounded_triangle_exact_composition(paper_triangle, s):
    """The rounded outline = tail + sharp nose - (kite - circular sector) at the apex,
    each piece by its own exact formula (junction frame, z down)."""
    g = paper_triangle(s)
    w, r, m = g.width_m, 0.0015, g.mass_kg
    h, q, alpha = s * w / 2, math.sqrt(1 + s * s), math.atan(s)
    lt = g.tail_length_m
    assert lt == pytest.approx((g.area_m2 - (s * w * w / 4 - r * r * (s - alpha))) / w, rel=1e-14)
    tail = np.array([w * lt, 0.0, -w * lt * lt / 2, w * lt * (w * w / 12 + lt * lt / 3)])
    nose = _triangle_props((-w / 2, 0), (w / 2, 0), (0, h))
    apex, centre = np.array([0.0, h]), np.array([0.0, h - r * q])
    t_left = apex + r * s * np.array([-1.0, -s]) / q
    t_right = apex + r * s * np.array([1.0, -s]) / q
    kite = _triangle_props(apex, t_left, centre) + _triangle_props(apex, centre, t_right)
    sec_area = alpha * r * r
    sec_centroid = centre + np.array([0.0, 2 * r * math.sin(alpha) / (3 * alpha)])
    sec_polar = alpha * r ** 4 / 2 + sec_area * centre @ centre \
        + 2 * sec_area * centre @ (sec_centroid - centre)
    sector = np.array([sec_area, 0.0, sec_area * sec_centroid[1], sec_polar])
    area, sx, sz, polar = tail + nose - kite + sector
    z_cm = sz / area
    i_mom = (polar - area * z_cm * z_cm) * m / area
    assert abs(sx) < 1e-18
    assert area == pytest.approx(g.area_m2, rel=1e-13)
    # the polygon's 48 chords on the arc miss ~1.3e-9 m^2 (s = 3) about 0.12 m from the COM,
    # which moves it by ~1.5e-8 m
    assert g.z_cm_m == pytest.approx(z_cm, abs=5e-8)
    assert g.moment_of_inertia_kg_m2 == pytest.approx(i_mom, rel=1e-6)


@pytest.mark.parametrize("ratio", [0.25, 0.5, 1.0])
def test_ellipse_mass_properties(paper_ellipse, ratio):
    g = paper_ellipse(ratio * 0.0965)
    w, big_l = g.width_m, g.nose_height_m
    lt = g.tail_length_m
    nose_area = math.pi * w * big_l / 4
    assert lt == pytest.approx((g.area_m2 - nose_area) / w, rel=1e-14)
    # half ellipse: centroid 4L/(3 pi) below the junction, polar moment about the junction
    # pi b L (b^2 + L^2) / 8 with b = W/2
    b = w / 2
    area = nose_area + w * lt
    sz = nose_area * 4 * big_l / (3 * math.pi) - w * lt * lt / 2
    polar = math.pi * b * big_l * (b * b + big_l * big_l) / 8 + w * lt * (w * w / 12 + lt * lt / 3)
    z_cm = sz / area
    assert g.polygon_area_m2 == pytest.approx(g.area_m2, rel=1e-5)
    assert g.z_cm_m == pytest.approx(z_cm, abs=1e-6)
    assert g.moment_of_inertia_kg_m2 == pytest.approx((polar - area * z_cm ** 2) * g.mass_kg
                                                      / area, rel=1e-5)


def _polygon_area_centroid(p):
    x, z = p[:, 0], p[:, 1]
    x1, z1 = np.roll(x, -1), np.roll(z, -1)
    cross = x * z1 - x1 * z
    a = cross.sum() / 2
    return abs(a), np.array([((x + x1) * cross).sum(), ((z + z1) * cross).sum()]) / (6 * a)


@pytest.mark.parametrize("theta", [-2.0, -0.3, 0.0, 0.1, 1.2, math.pi])
def test_outline_rotates_rigidly(paper_triangle, theta):
    g = paper_triangle(1.5)
    com = np.array([0.031, -0.2])
    poly = g.outline(theta, com)
    area, centroid = _polygon_area_centroid(poly)
    assert area == pytest.approx(g.polygon_area_m2, rel=1e-12)
    assert np.allclose(centroid, com, atol=1e-12)            # body origin = COM
    body = g.outline_body
    d_body = np.hypot(*(body - body[0]).T)
    d_world = np.hypot(*(poly - poly[0]).T)
    assert np.allclose(d_body, d_world, atol=1e-14)          # rigid
    # the tip is an outline vertex, and it is where the rotation says
    tip = g.tip_point(theta, com)
    assert np.min(np.hypot(*(poly - tip).T)) < 1e-14
    assert np.allclose(tip, rotation_matrix(theta) @ g.tip_body + com, atol=1e-15)
    if theta == math.pi:
        assert np.allclose(poly - com, -body, atol=1e-15)    # point reflection


def test_tilt_sign_and_pixels(paper_triangle):
    g = paper_triangle(2.0)
    depth = g.tip_body[1]
    assert g.tip_point(0.1)[0] > 0                            # SPEC: theta > 0 -> tip at +x
    assert np.allclose(g.tip_point(math.pi / 2), [depth, 0.0], atol=1e-15)
    m_per_px, com_px = 5e-4, np.array([300.0, 80.0])
    in_px = g.outline(0.4, com_px * m_per_px) / m_per_px
    assert np.allclose(in_px, g.outline_body @ rotation_matrix(0.4).T / m_per_px + com_px)


@pytest.mark.parametrize("s", [0.5, 1.0, 3.0])
def test_tip_point_and_lowest_depth(paper_triangle, s):
    g = paper_triangle(s)
    r, q = 0.0015, math.sqrt(1 + s * s)
    junction_to_tip = s * g.width_m / 2 - r * q + r
    assert abs(g.tip_body[0]) < 1e-15
    assert g.tip_body[1] == pytest.approx(junction_to_tip - g.z_cm_m, rel=1e-14)
    assert np.allclose(g.apex_body, [0.0, s * g.width_m / 2 - g.z_cm_m])
    assert np.allclose(g.junction_body, [0.0, -g.z_cm_m])
    assert g.lowest_depth_m(0.0) == pytest.approx(g.tip_body[1], rel=1e-14)
    # while the arc holds the lowest point, it lies r below the arc's centre
    centre = g.apex_body - np.array([0.0, r * q])
    for theta in np.linspace(-0.9, 0.9, 7) * math.atan(s):
        expect = (rotation_matrix(theta) @ centre)[1] + r
        assert g.lowest_depth_m(theta) == pytest.approx(expect, abs=r * 4e-4)  # chord sagitta


def _collision_cases(paper_triangle, paper_ellipse):
    return [paper_triangle(s, tip_radius_m=0.0) for s in (0.0, 0.7, 3.0)] + \
        [paper_ellipse(0.0965 * f) for f in (0.2, 0.5, 1.3)]


@pytest.mark.parametrize("case", range(6))
@pytest.mark.parametrize("theta", [0.0, 0.15, -0.6])
def test_leading_surface_normals(paper_triangle, paper_ellipse, case, theta):
    g = _collision_cases(paper_triangle, paper_ellipse)[case]
    full = g.surface(theta, leading_only=False)
    lead = g.surface(theta)
    assert np.allclose(np.hypot(*full.normals.T), 1.0, atol=1e-14)
    assert np.all(lead.cos_phi > 0)
    assert np.allclose(lead.cos_phi, lead.normals[:, 1])      # motion straight down
    assert len(lead.cos_phi) == np.count_nonzero(full.cos_phi > 0)
    # outward: just outside along +n, inside along -n (sharp noses: the outline is the surface)
    poly = PolygonPath(g.outline(theta))
    eps = 1e-6
    assert not poly.contains_points(full.midpoints + eps * full.normals).any()
    assert poly.contains_points(full.midpoints - eps * full.normals).all()
    # closing the surface with the top wall (normal -n_axis, length W) gives sum n dl = 0
    axis_up = rotation_matrix(theta) @ np.array([0.0, -1.0])
    closed = (full.normals * full.lengths_m[:, None]).sum(axis=0) + g.width_m * axis_up
    assert np.allclose(closed, 0.0, atol=1e-12)
    # at zero tilt the tail walls do not lead; tilted, exactly one does
    walls = lead.section == SECTION_TAIL
    assert walls.any() == (theta != 0.0)


# --------------------------------------------------------------------------- properties
W_M = st.floats(0.02, 0.2)
SLOPES = st.floats(0.0, 4.0)
TAILS = st.floats(0.01, 0.3)      # tail length in units of W
THETAS = st.floats(-1.2, 1.2)
SETTINGS = settings(max_examples=40, deadline=None)


def _triangle(w, s, tail, r_frac=0.0):
    r = r_frac * s * w / 2 / max(1.0, s) / math.sqrt(1 + s * s) if s > 0 else 0.0
    it = Intruder("triangle", w, 1.0, 1.0, slope=s, tip_radius_m=r)
    area = nose_area_m2(it) + tail * w * w
    return IntruderGeometry(Intruder("triangle", w, area, 0.2, slope=s, tip_radius_m=r))


def _ellipse(w, ratio, tail):
    length = ratio * w / 2
    return IntruderGeometry(Intruder("ellipse", w, math.pi * w * length / 4 + tail * w * w, 0.2,
                                     nose_length_m=length))


@SETTINGS
@given(w=W_M, s=SLOPES, tail=TAILS, r_frac=st.floats(0.0, 0.5))
def test_symmetric_triangle_has_no_torque_upright(w, s, tail, r_frac):
    g = _triangle(w, s, tail, r_frac)
    assert abs(torque_integral_J(g, 0.0)) < 1e-12 * w * w


@SETTINGS
@given(w=W_M, ratio=st.floats(0.1, 5.0), tail=TAILS)
def test_symmetric_ellipse_has_no_torque_upright(w, ratio, tail):
    g = _ellipse(w, ratio, tail)
    assert abs(torque_integral_J(g, 0.0)) < 1e-12 * w * w


@SETTINGS
@given(w=W_M, s=SLOPES, tail=TAILS, theta=THETAS)
def test_triangle_torque_is_odd(w, s, tail, theta):
    g = _triangle(w, s, tail)
    j_plus, j_minus = torque_integral_J(g, theta), torque_integral_J(g, -theta)
    assert abs(j_plus + j_minus) < 1e-12 * w * w * (1 + tail) ** 2


@SETTINGS
@given(w=W_M, ratio=st.floats(0.1, 5.0), tail=TAILS, theta=THETAS)
def test_ellipse_torque_is_odd(w, ratio, tail, theta):
    g = _ellipse(w, ratio, tail)
    j_plus, j_minus = torque_integral_J(g, theta), torque_integral_J(g, -theta)
    assert abs(j_plus + j_minus) < 1e-12 * w * w * (1 + tail + ratio) ** 2


@SETTINGS
@given(w=W_M, s1=st.floats(0.0, 3.0), ds=st.floats(1e-3, 1.0), tail=TAILS)
def test_shape_factor_decreases_with_slope(w, s1, ds, tail):
    i1 = shape_factor(_triangle(w, s1, tail))
    i2 = shape_factor(_triangle(w, s1 + ds, tail))
    assert i2 < i1 <= w * (1 + 1e-12)
    assert i1 == pytest.approx(w / (1 + s1 * s1), rel=1e-12)


@SETTINGS
@given(w=W_M, r1=st.floats(0.05, 5.0), dr=st.floats(0.01, 3.0), tail=TAILS)
def test_ellipse_shape_factor_below_width_and_decreasing(w, r1, dr, tail):
    i1 = shape_factor(_ellipse(w, r1, tail))
    i2 = shape_factor(_ellipse(w, r1 + dr, tail))
    assert i2 < i1 <= w

"""Regions placed from the geometry: checked pixel by pixel against brute-force distances."""

import math

import numpy as np
import pytest
from matplotlib.path import Path as PolygonPath

from photoimpact.regions import (CLUSTER_DEPTH_HALF_WIDTHS, DEFAULT_MARGIN_PX, regions_for_frame,
                                 union_window)

M_PER_PX = 5.0e-4
GRAIN_M = 0.0052
D_PX = GRAIN_M / M_PER_PX
FRAME = (584, 256)


def outline_px(geom, u, r, theta):
    return geom.outline(theta, (u * M_PER_PX, r * M_PER_PX)) / M_PER_PX


def seg_distance(p, a, b):
    """Distance of points p (n, 2) to segment a-b and the projection parameter t."""
    ab = b - a
    t = ((p - a) @ ab) / (ab @ ab)
    tc = np.clip(t, 0.0, 1.0)
    return np.hypot(*(p - (a + tc[:, None] * ab)).T), t


def full_mask(region, shape=FRAME):
    m = np.zeros(shape, bool)
    m[region.rows, region.cols] = region.mask
    return m


def pixel_centres(shape=FRAME):
    rr, cc = np.mgrid[0:shape[0], 0:shape[1]]
    return np.stack([cc.ravel(), rr.ravel()], axis=1).astype(float)


@pytest.mark.parametrize("slope,theta", [(1.5, 0.07), (3.0, -0.05), (0.5, 0.0)])
def test_side_band_is_exactly_the_strip_outside_the_side(paper_triangle, slope, theta):
    geom = paper_triangle(slope)
    u, r = 127.3, 150.6
    regs = regions_for_frame(geom, u, r, theta, M_PER_PX, GRAIN_M, FRAME)
    poly = outline_px(geom, u, r, theta)
    p = pixel_centres()
    tip = geom.tip_point(theta, (u * M_PER_PX, r * M_PER_PX)) / M_PER_PX
    far_tip = np.hypot(*(p - tip).T) > D_PX
    outside = ~PolygonPath(poly).contains_points(p)
    for name, (a, b) in (("left", (poly[0], poly[1])), ("right", (poly[-4 - 1], poly[-4]))):
        # left side: junction -> first tip vertex; right side: last tip vertex -> junction
        if name == "right":
            idx = np.flatnonzero(geom.outline_section == 2)[0]
            a, b = poly[idx], poly[idx + 1]
        _, t = seg_distance(p, a, b)
        tang = (b - a) / np.hypot(*(b - a))
        out_dist = (p - a) @ np.array([-tang[1], tang[0]])     # along the outward normal
        want = (outside & far_tip & (t >= 0) & (t <= 1) & (out_dist >= DEFAULT_MARGIN_PX)
                & (out_dist <= DEFAULT_MARGIN_PX + D_PX)).reshape(FRAME)
        got = full_mask(regs[name])
        # boundaries: only pixel centres within 1e-6 px of an edge may differ
        assert np.count_nonzero(got ^ want) <= 2, name
        assert regs[name].n_px > 0.9 * D_PX * np.hypot(*(b - a)) - math.pi * D_PX ** 2


def test_arc_coordinate_is_the_distance_along_the_side(paper_triangle):
    geom = paper_triangle(1.5)
    u, r, theta = 128.4, 140.2, 0.03
    reg = regions_for_frame(geom, u, r, theta, M_PER_PX, GRAIN_M, FRAME)["left"]
    poly = outline_px(geom, u, r, theta)
    arc = reg.arc()
    rr, cc = np.nonzero(reg.mask)
    p = np.stack([cc + reg.cols.start, rr + reg.rows.start], axis=1).astype(float)
    a, b = poly[0], poly[1]
    expect = (p - a) @ (b - a) / np.hypot(*(b - a))
    assert np.allclose(arc[rr, cc], expect, atol=1e-9)
    # the side's outward normal, rotated to the tilt, points down-left
    n = reg.arc_normals[len(reg.arc_normals) // 2]
    assert n[0] < 0 < n[1] and np.hypot(*n) == pytest.approx(1.0)


def test_flat_nose_bands_have_the_analytic_area(paper_triangle):
    """s = 0: each band is a W/2 x d rectangle; pixel counts average to its area."""
    geom = paper_triangle(0.0)
    rng = np.random.default_rng(2)
    counts = []
    for _ in range(20):
        u, r, theta = 127 + rng.uniform(0, 1), 150 + rng.uniform(0, 1), rng.uniform(-0.05, 0.05)
        regs = regions_for_frame(geom, u, r, theta, M_PER_PX, GRAIN_M, FRAME)
        assert "tip" not in regs
        counts.append(regs["left"].n_px)
    area = geom.width_m / 2 / M_PER_PX * D_PX
    assert np.mean(counts) == pytest.approx(area, rel=0.005)


def test_mirror_symmetry_and_disjoint_force_regions(paper_triangle):
    geom = paper_triangle(1.5)
    regs = regions_for_frame(geom, 127.0, 160.25, 0.0, M_PER_PX, GRAIN_M, FRAME)
    left, right, tip = (full_mask(regs[n]) for n in ("left", "right", "tip"))
    assert not (left & right).any() and not (left & tip).any() and not (right & tip).any()
    assert np.count_nonzero(left ^ right[:, ::-1][:, np.r_[1:FRAME[1], 0]]) <= 4
    assert abs(regs["tip"].n_px - np.count_nonzero(tip[:, ::-1][:, np.r_[1:FRAME[1], 0]])) <= 2


def test_tip_region_is_the_disk_outside_the_outline(paper_triangle):
    geom = paper_triangle(2.0)
    u, r, theta = 127.6, 150.3, -0.04
    reg = regions_for_frame(geom, u, r, theta, M_PER_PX, GRAIN_M, FRAME)["tip"]
    poly = outline_px(geom, u, r, theta)
    p = pixel_centres()
    tip = geom.tip_point(theta, (u * M_PER_PX, r * M_PER_PX)) / M_PER_PX
    segs = np.stack([poly, np.roll(poly, -1, axis=0)], axis=1)
    dist = np.min([seg_distance(p, a, b)[0] for a, b in segs], axis=0)
    outside = ~PolygonPath(poly).contains_points(p)
    want = (outside & (dist >= DEFAULT_MARGIN_PX) & (np.hypot(*(p - tip).T) <= D_PX)).reshape(FRAME)
    assert np.count_nonzero(full_mask(reg) ^ want) <= 2
    # most of a disk of one grain diameter (the nose's wedge and the margin are cut out)
    assert 0.5 * math.pi * D_PX ** 2 < reg.n_px < 0.9 * math.pi * D_PX ** 2


def test_ellipse_has_no_tip_and_curved_bands(paper_ellipse):
    geom = paper_ellipse(0.04825)
    regs = regions_for_frame(geom, 127.2, 150.0, 0.1, M_PER_PX, GRAIN_M, FRAME)
    assert "tip" not in regs and set(regs) == {"left", "right", "nose", "edge", "cluster"}
    # a band along a quarter circle of radius W/2: area = d * (pi/2) * (R + m + d/2)
    radius = geom.width_m / 2 / M_PER_PX
    area = D_PX * 0.5 * math.pi * (radius + DEFAULT_MARGIN_PX + 0.5 * D_PX)
    assert regs["left"].n_px == pytest.approx(area, rel=0.01)
    assert regs["right"].n_px == pytest.approx(area, rel=0.01)
    normals = regs["left"].arc_normals
    assert normals[0][0] < -0.9 and normals[-1][1] > 0.9     # from sideways to downwards


def test_zones_and_clipping(paper_triangle):
    geom = paper_triangle(1.0)
    u, r, theta = 127.5, 300.2, 0.02
    regs = regions_for_frame(geom, u, r, theta, M_PER_PX, GRAIN_M, FRAME)
    edge, cluster = full_mask(regs["edge"]), full_mask(regs["cluster"])
    assert not (edge & ~cluster).any()
    poly = outline_px(geom, u, r, theta)
    p = pixel_centres()
    segs = np.stack([poly, np.roll(poly, -1, axis=0)], axis=1)
    dist = np.min([seg_distance(p, a, b)[0] for a, b in segs], axis=0).reshape(FRAME)
    depth = CLUSTER_DEPTH_HALF_WIDTHS * geom.width_m / 2 / M_PER_PX + DEFAULT_MARGIN_PX
    # the offset rounds the outline's corners with chords: within 0.2 px at 146 px depth
    assert depth - 1.0 < dist[cluster].max() <= depth + 0.2
    assert dist[cluster].min() >= DEFAULT_MARGIN_PX - 1e-6
    assert dist[edge].max() <= DEFAULT_MARGIN_PX + D_PX + 1e-6
    # the zone reaches the frame's bottom: clipped, with a 1-px border kept free
    assert regs["cluster"].rows.stop == FRAME[0] - 1 and regs["cluster"].coverage < 1
    assert not cluster[-1].any() and not cluster[:, 0].any() and not cluster[:, -1].any()
    assert regs["edge"].coverage == 1.0


def test_partly_out_of_frame_and_bad_pose(paper_triangle):
    geom = paper_triangle(1.5)
    regs = regions_for_frame(geom, 205.0, 150.0, 0.0, M_PER_PX, GRAIN_M, FRAME)
    assert 0.3 < regs["right"].coverage < 0.9 and regs["left"].coverage == 1.0
    assert regs["right"].cols.stop <= FRAME[1] - 1
    assert regions_for_frame(geom, np.nan, 150.0, 0.0, M_PER_PX, GRAIN_M, FRAME) == {}
    gone = regions_for_frame(geom, 900.0, 150.0, 0.0, M_PER_PX, GRAIN_M, FRAME)
    assert all(reg.n_px == 0 for reg in gone.values())
    assert union_window(gone, FRAME) == (slice(0, 0), slice(0, 0))


def test_union_window_holds_every_region_with_halo(paper_triangle):
    geom = paper_triangle(1.5)
    regs = regions_for_frame(geom, 127.0, 150.0, 0.0, M_PER_PX, GRAIN_M, FRAME,
                             names=("left", "right", "tip"))
    rows, cols = union_window(regs, FRAME)
    for reg in regs.values():
        rr, cc = reg.rows, reg.cols
        assert rows.start <= rr.start - 1 and rr.stop + 1 <= rows.stop
        assert cols.start <= cc.start - 1 and cc.stop + 1 <= cols.stop
        r_, c_, m_ = reg                        # unpacks as (rows, cols, mask)
        assert m_.shape == (r_.stop - r_.start, c_.stop - c_.start)


def test_regions_stay_in_the_bed(paper_triangle):
    """With the surface row given, no region pixel lies above the bed."""
    geom = paper_triangle(1.5)
    regs = regions_for_frame(geom, 127.0, 60.0, 0.0, M_PER_PX, GRAIN_M, FRAME,
                             surface_row=150.3)
    for reg in regs.values():
        assert reg.rows.start >= 151
    free = regions_for_frame(geom, 127.0, 60.0, 0.0, M_PER_PX, GRAIN_M, FRAME)
    assert regs["left"].full_px == free["left"].full_px
    assert regs["left"].n_px < free["left"].n_px


def test_bright_intruders_get_a_wider_margin():
    from photoimpact.regions import BRIGHT_INTRUDER_MARGIN_PX, default_margin_px
    assert default_margin_px("dark") == DEFAULT_MARGIN_PX
    assert default_margin_px("bright") == BRIGHT_INTRUDER_MARGIN_PX > DEFAULT_MARGIN_PX


def test_zone_polygon_scan_keeps_exactly_the_quads_pixels(paper_triangle, paper_ellipse):
    """The zones' one-polygon scan gives the pixels of the strip's quads, none twice."""
    from photoimpact.regions import (CIRCLE_KEEP_INSIDE, CIRCLE_NONE, _Strip,
                                     _strip_polygon_spans, _strip_spans, region_template)

    def mask(spans):                  # pixels counted as often as the spans hold them
        m = np.zeros((FRAME[0], FRAME[1] + 1), np.int32)
        rows, j0, j1 = spans[:, :3].astype(int).T
        np.add.at(m, (rows, j0), 1)
        np.add.at(m, (rows, j1 + 1), -1)
        return np.cumsum(m, axis=1)[:, :-1]

    rng = np.random.default_rng(3)
    for geom in (paper_triangle(1.5), paper_triangle(0.0), paper_ellipse(0.05)):
        tpl = region_template(geom, M_PER_PX, GRAIN_M, DEFAULT_MARGIN_PX)
        nose = tpl.nose
        assert nose.convex
        for _ in range(12):
            u, r, th = rng.uniform(-30, 290), rng.uniform(-60, 620), rng.uniform(-0.6, 0.6)
            c, s = math.cos(th), math.sin(th)
            clip = (int(rng.integers(1, 120)), FRAME[0] - 2, 1, FRAME[1] - 2)
            for d_out, circle in ((tpl.edge_px, (0.0, 0.0, 0.0, CIRCLE_NONE)),
                                  (tpl.cluster_px, (0.0, 0.0, 0.0, CIRCLE_NONE)),
                                  (2 * D_PX, (u, r + 40.0, D_PX, CIRCLE_KEEP_INSIDE))):
                args = (c, s, u, r, 1.5, 1.5 + d_out, *circle, *clip)
                quads = _strip_spans(nose.pts, nose.normals, nose.arc, *args)
                poly = _strip_polygon_spans(nose.pts, nose.normals, *args)
                mq, mp = mask(quads[0]), mask(poly[0])
                assert mq.max() <= 1 and mp.max() <= 1
                assert np.array_equal(mq, mp)
                assert quads[1:2] + quads[3:] == poly[1:2] + poly[3:]     # n_full, n_px
                assert np.array_equal(quads[2], poly[2])                   # box
                assert len(poly[0]) <= len(quads[0])
    # an arc run one way has its normals pointing away from its centre, run the other
    # way towards it (a concave piece of outline): that one is left to the quads
    t = np.linspace(0.2, 1.0, 12)
    arc = 50.0 * np.stack([np.cos(t), np.sin(t)], axis=1)
    strips = [_Strip(arc), _Strip(arc[::-1])]
    for st in strips:
        centre_side = np.sum(st.normals * -st.pts, axis=1)      # > 0: towards the centre
        assert st.convex == bool(np.all(centre_side < 0))
    assert strips[0].convex != strips[1].convex


def test_force_band_joins_are_coarser_within_the_tolerance(paper_triangle):
    """The force band's strip mitres the rounded tip's turns (its offset is small), the
    zones' strip keeps its fans; both stay within the miter tolerance at their offsets."""
    import math
    from photoimpact.regions import (MAX_MITER_TURN_RAD, MITER_TOLERANCE_PX, _miter_turn_for,
                                     region_template)
    geom = paper_triangle(1.5)
    tpl = region_template(geom, M_PER_PX, GRAIN_M, 3.0)
    band_out = tpl.margin_px + tpl.band_px
    turn = _miter_turn_for(band_out)
    assert band_out * (1.0 / math.cos(turn / 2.0) - 1.0) == pytest.approx(MITER_TOLERANCE_PX)
    assert turn > MAX_MITER_TURN_RAD and _miter_turn_for(150.0) == MAX_MITER_TURN_RAD
    assert len(tpl.band.pts) < len(tpl.nose.pts)
    np.testing.assert_allclose(tpl.band.arc[-1], tpl.nose.arc[-1])      # the same outline

"""Regions placed on each frame from the intruder's pose: where G^2 and bright pixels count.

Every region is built from the one intruder outline of :mod:`photoimpact.geometry`
(rotated to the frame's tilt and moved to its centre of mass), in pixel units
(``u`` = column, ``r`` = row, pixel centres at integers). A pixel belongs to a
region when its centre lies inside it.

Regions (Clark, Petersen & Behringer, Sec. II A and Sec. III, Fig. "photodrag")
---------------------------------------------------------------------------------
``left``, ``right``
    Bands one grain diameter wide just outside each half of the nose, starting
    ``margin_px`` outside the outline so that the intruder's blurred edge stays
    out. Each pixel carries an *arc coordinate* (distance along the side from the
    junction, px) so that G^2 can be summed per grain-sized patch along the side.
    Triangles with a tip leave the tip disk out of both bands.
``nose``
    The force regions' union: one band one grain wide along the whole nose, from
    the margin outwards, with its arc coordinate; the forces of ``left``, ``right``
    and ``tip`` are measured on it, patch by patch (:mod:`photoimpact.stages.g2`),
    the tip's being the patches within :data:`TIP_HALF_WINDOW_GRAINS` of the apex.
``tip``
    Triangles with ``s > 0`` only: the pixels within one grain diameter of the
    lowest point of the nose and at least ``margin_px`` outside the outline; its
    arc coordinate is the angle around the tip times :data:`TIP_ARC_RADIUS_FRACTION`
    of that radius.
``edge``
    Pixels within one grain diameter of the leading edge (the whole nose), from the
    margin outwards: the paper's "within one particle diameter of the intruder nose".
``cluster``
    Pixels within 1.5 intruder half-widths below the leading edge (the paper's
    "1.5 intruder radii from the bottom edge of a circular intruder").

How a region is stored
----------------------
A strip along a piece of the outline (offset along the outline's normals from
``d_in`` to ``d_out``) is cut into convex quads, one per outline segment, and each
quad is scan-converted into *spans*: runs of pixels on one row. A region is the
list of its spans (optionally cut by a circle), clipped to the frame minus a
one-pixel border so the G^2 stencil always has its neighbours. Consumers (G^2
sums, bright-pixel counts) walk the spans, so only the region's pixels are ever
touched; a boolean mask over the bounding box is made only on request
(:class:`Region` unpacks as ``(rows, cols, mask)``). The zones, which need no arc
coordinate, are scan-converted as one polygon where the quads tile it (a convex
nose): the same pixels in one run per row instead of one per quad.

Polygons are scan-converted by hand because ``cv2.fillPoly`` also fills pixels
the boundary merely touches (about half a pixel of dilation, ~10 % on a band one
grain wide) and gives no per-pixel arc coordinate.
"""

from __future__ import annotations

import math
from functools import lru_cache

import cv2
import numpy as np
from numba import njit

from .geometry import SECTION_LEFT, SECTION_RIGHT, SECTION_TAIL, IntruderGeometry

#: Gap between the outline and the start of every region [px]: the intruder's edge,
#: blurred by the optics and by motion, must not enter the G^2 bands. For a dark
#: intruder 1.5 px is enough, because G^2 is taken of the positive part of the
#: flattened frame (:data:`photoimpact.stages.g2.CLIP_NEGATIVE`), which removes the
#: dark edge's ramp.
DEFAULT_MARGIN_PX = 1.5
#: The same for a bright intruder, whose edge ramp is positive and stays: on the
#: synthetic stacks a 1.5 px margin triples the side forces, 3 px leaves them within
#: 5 % (the stencil reaches one pixel further than the margin, the blur ~2 px).
BRIGHT_INTRUDER_MARGIN_PX = 3.0
#: The force band's margin [px], for either intruder: the G^2 stencil reads one pixel
#: further than the margin, and within ~2 px of a dark outline the blurred edge (optics
#: ~0.6 px, motion, pose error) clips the bed's noise to zero, which the noise floor
#: (taken for bed pixels) then over-subtracts. With the patches below the dead zone
#: read (:data:`photoimpact.stages.g2.DEFAULT_LOW_END`) an unloaded band along an
#: s = 3 triangle's sides read -0.09 N per side and frame at 1.5 px and +0.01 N at 3 px
#: (0.75 mm/px); the chains' reading moved by under 0.02 between 0.5 and 3 px (two
#: 0.5 mm/px stacks). The cluster zones keep :func:`default_margin_px`.
FORCE_MARGIN_PX = 3.0
#: Width of the side bands, in grain diameters (the first layer of grains along the
#: side, Clark et al., Fig. photodrag).
BAND_WIDTH_GRAINS = 1.0
#: Radius of the tip region, in grain diameters.
TIP_RADIUS_GRAINS = 1.0
#: Radius, as a fraction of the tip radius, at which the tip's angle coordinate is
#: turned into a length: the first grains at the tip have their centres there, so a
#: grain-sized patch along it spans one grain.
TIP_ARC_RADIUS_FRACTION = 0.75
#: Half-length of the tip's window along the nose band, in grain diameters: the patches
#: (one per loaded grain, see :mod:`photoimpact.stages.g2`) whose peak lies within it
#: of the apex are the tip's; the window is one grain long, the grain pressing on the
#: tip. (A tip disk one grain in radius, measured apart from the side bands, took 10-24 %
#: of each side's chains near a blunt tip and split the tip's own chains between three
#: regions, each piece read through the curve on its own: +20-40 % for s = 0.5.)
TIP_HALF_WINDOW_GRAINS = 0.5
#: Width of the edge zone of the cluster-size estimate, in grain diameters (Sec. II A).
EDGE_WIDTH_GRAINS = 1.0
#: Depth of the cluster zone below the leading edge, in intruder half-widths
#: (Sec. II A: "1.5 intruder radii from the bottom edge").
CLUSTER_DEPTH_HALF_WIDTHS = 1.5
#: Largest turn of the outline's normal [rad] joined by a straight miter when the
#: outline is offset; sharper corners get a fan of normals (a round join). A miter
#: of 5 deg overshoots the true offset by 0.1 % of the offset distance.
MAX_MITER_TURN_RAD = math.radians(5.0)
#: A strip offset no further than a known distance may join coarser: its turns up to
#: the angle whose miter (or fan chord) overshoots by this much at that distance [px]
#: are mitred. The force band (~10-13 px out) then joins turns up to ~15 deg: the
#: rounded tips' vertices (5-10 deg apart) need no fan, the s = 1.5 band has 19
#: vertices instead of 49, and the force kernel takes ~6 us (9 %) less per frame.
MITER_TOLERANCE_PX = 0.12
#: Chord tolerance [px] when the drawn outline is thinned for the strips (the
#: outline's sub-pixel vertices are far denser than needed for scan conversion).
STRIP_TOLERANCE_PX = 0.02

FORCE_REGIONS = ("left", "right", "tip")
#: The force regions' union: one band along the whole nose, measured as one profile
#: and split into left, right and tip patch by patch (:func:`photoimpact.stages.g2.region_forces`).
NOSE_REGION = "nose"


def default_margin_px(appearance: str) -> float:
    """Region margin for a ``dark`` or ``bright`` intruder (scene ``intruder.appearance``)."""
    return BRIGHT_INTRUDER_MARGIN_PX if appearance == "bright" else DEFAULT_MARGIN_PX


def default_force_margin_px(appearance: str) -> float:
    """The force band's margin for a ``dark`` or ``bright`` intruder (:data:`FORCE_MARGIN_PX`)."""
    return max(FORCE_MARGIN_PX, default_margin_px(appearance))

ZONE_REGIONS = ("edge", "cluster")
ALL_REGIONS = FORCE_REGIONS + ZONE_REGIONS

# span record columns
SPAN_ROW, SPAN_J0, SPAN_J1 = 0, 1, 2          # row, first col, last col (inclusive)
SPAN_T0, SPAN_DT, SPAN_S0, SPAN_S1 = 3, 4, 5, 6  # arc(j) = s0 + clip(t0 + j dt, 0, 1) (s1 - s0)
SPAN_FIELDS = 7

CIRCLE_NONE, CIRCLE_KEEP_INSIDE, CIRCLE_CUT_OUT = 0, 1, 2


# --------------------------------------------------------------------------- spans

@njit(cache=True, nogil=True)
def _strip_spans(pts, nrm, arc, cos_t, sin_t, com_u, com_r, d_in, d_out,
                 circ_u, circ_r, circ_rad, circ_mode, row_lo, row_hi, col_lo, col_hi):
    """Scan-convert a strip along a polyline into spans, cut by a circle, clipped to a box.

    The strip runs along the body-frame polyline ``pts`` (px) with vertex offset
    directions ``nrm``, rotated by the tilt (``x' = x cos + z sin``,
    ``z' = -x sin + z cos``) and moved to the centre of mass, between the offsets
    ``d_in`` and ``d_out``; each segment gives one convex quad. A pixel is in a
    quad when its centre is (half-open rule: left/top edges in, right/bottom edges
    out, so quads sharing an edge never share a pixel). The arc coordinate of a
    pixel is its projection on the quad's inner edge, mapped linearly onto the
    segment's arc range.

    Returns
    -------
    spans : ndarray (n, SPAN_FIELDS) float64
        Clipped to rows [row_lo, row_hi] and cols [col_lo, col_hi].
    n_full : int
        Pixels before clipping.
    box : ndarray (4,) int64
        Bounding box of the spans ``r0, r1, c0, c1`` (half-open); zeros when empty.
    n_px : int
        Pixels of the spans.
    """
    n_q = pts.shape[0] - 1
    qu = np.empty((n_q, 4))
    qr = np.empty((n_q, 4))
    for k in range(n_q):
        for v in range(4):
            idx = k + (1 if (v == 1 or v == 2) else 0)
            dist = d_in if v < 2 else d_out
            bx = pts[idx, 0] + dist * nrm[idx, 0]
            bz = pts[idx, 1] + dist * nrm[idx, 1]
            qu[k, v] = com_u + bx * cos_t + bz * sin_t
            qr[k, v] = com_r - bx * sin_t + bz * cos_t
    s_start = arc[:-1]
    s_end = arc[1:]
    n_q = qu.shape[0]
    cap = 0
    for k in range(n_q):
        lo = qr[k, 0]
        hi = qr[k, 0]
        for v in range(1, 4):
            lo = min(lo, qr[k, v])
            hi = max(hi, qr[k, v])
        cap += 2 * (int(hi - lo) + 2)
    out = np.empty((max(cap, 1), SPAN_FIELDS))
    n = 0
    n_full = 0
    xs = np.empty(4)
    rad2 = circ_rad * circ_rad
    for k in range(n_q):
        rmin = qr[k, 0]
        rmax = qr[k, 0]
        for v in range(1, 4):
            rmin = min(rmin, qr[k, v])
            rmax = max(rmax, qr[k, v])
        au, ar = qu[k, 0], qr[k, 0]
        bu, br = qu[k, 1] - au, qr[k, 1] - ar
        base2 = bu * bu + br * br
        i0 = int(math.ceil(rmin))
        i1 = int(math.ceil(rmax)) - 1
        if circ_mode == CIRCLE_KEEP_INSIDE:
            # only the circle's rows and columns can keep pixels (a row beyond it
            # keeps none; one pixel of slack either side, the test below decides)
            i0 = max(i0, int(math.floor(circ_r - circ_rad)) - 1)
            i1 = min(i1, int(math.ceil(circ_r + circ_rad)) + 1)
            umin = min(min(qu[k, 0], qu[k, 1]), min(qu[k, 2], qu[k, 3]))
            umax = max(max(qu[k, 0], qu[k, 1]), max(qu[k, 2], qu[k, 3]))
            if umax < circ_u - circ_rad - 1.0 or umin > circ_u + circ_rad + 1.0:
                continue
        for i in range(i0, i1 + 1):
            y = float(i)
            m = 0
            for v in range(4):
                y1, y2 = qr[k, v], qr[k, (v + 1) % 4]
                if (y1 <= y < y2) or (y2 <= y < y1):
                    x1, x2 = qu[k, v], qu[k, (v + 1) % 4]
                    xs[m] = x1 + (y - y1) * (x2 - x1) / (y2 - y1)
                    m += 1
            if m < 2:
                continue
            xa, xb = xs[0], xs[0]
            for q in range(1, m):
                xa = min(xa, xs[q])
                xb = max(xb, xs[q])
            ja = int(math.ceil(xa))
            jb = int(math.ceil(xb)) - 1
            if jb < ja:
                continue
            if base2 > 0:
                t0 = ((0.0 - au) * bu + (y - ar) * br) / base2
                dt = bu / base2
            else:
                t0 = 0.0
                dt = 0.0
            n, n_full = _emit_row(out, n, n_full, i, ja, jb, t0, dt, s_start[k], s_end[k],
                                  circ_u, circ_r, rad2, circ_mode, row_lo, row_hi, col_lo,
                                  col_hi)
    box, n_px = _spans_box(out, n)
    return out[:n], n_full, box, n_px


@njit(cache=True, nogil=True, inline="always")
def _emit_row(out, n, n_full, i, ja, jb, t0, dt, s0, s1, circ_u, circ_r, rad2, circ_mode,
              row_lo, row_hi, col_lo, col_hi):
    """Append the run ``[ja, jb]`` of row ``i``, cut by the circle and clipped, to ``out``.

    Returns the new span count and the new pixel count before clipping.
    """
    y = float(i)
    # circle cut: pieces [ja, jb] kept
    pa0, pb0, pa1, pb1 = ja, jb, 1, 0          # second piece empty
    if circ_mode != 0:
        dy = y - circ_r
        h2 = rad2 - dy * dy
        if h2 >= 0:
            hw = math.sqrt(h2)
            ca = int(math.ceil(circ_u - hw))      # inside: ca..cb
            cb = int(math.floor(circ_u + hw))
        else:
            ca, cb = 1, 0
        if circ_mode == 1:
            pa0, pb0 = max(ja, ca), min(jb, cb)
        else:
            if cb < ca or cb < ja or ca > jb:
                pass
            else:
                pa0, pb0 = ja, ca - 1
                pa1, pb1 = cb + 1, jb
    for piece in range(2):
        a_ = pa0 if piece == 0 else pa1
        b_ = pb0 if piece == 0 else pb1
        if b_ < a_:
            continue
        n_full += b_ - a_ + 1
        if i < row_lo or i > row_hi:
            continue
        a_ = max(a_, col_lo)
        b_ = min(b_, col_hi)
        if b_ < a_:
            continue
        out[n, 0] = i
        out[n, 1] = a_
        out[n, 2] = b_
        out[n, 3] = t0
        out[n, 4] = dt
        out[n, 5] = s0
        out[n, 6] = s1
        n += 1
    return n, n_full


@njit(cache=True, nogil=True)
def _spans_box(out, n):
    """Bounding box ``r0, r1, c0, c1`` (half-open; zeros when empty) and pixels of ``out[:n]``."""
    box = np.zeros(4, np.int64)
    n_px = 0
    if n > 0:
        box[0], box[1], box[2], box[3] = out[0, 0], out[0, 0] + 1, out[0, 1], out[0, 2] + 1
        for q in range(n):
            box[0] = min(box[0], int(out[q, 0]))
            box[1] = max(box[1], int(out[q, 0]) + 1)
            box[2] = min(box[2], int(out[q, 1]))
            box[3] = max(box[3], int(out[q, 2]) + 1)
            n_px += int(out[q, 2] - out[q, 1]) + 1
    return box, n_px


@njit(cache=True, nogil=True)
def _strip_polygon_spans(pts, nrm, cos_t, sin_t, com_u, com_r, d_in, d_out,
                         circ_u, circ_r, circ_rad, circ_mode, row_lo, row_hi, col_lo, col_hi):
    """The pixels of :func:`_strip_spans`, scan-converted as one polygon (no arc coordinate).

    Where the strip's quads tile it (an outline that turns one way only, offsets
    outward: :attr:`_Strip.convex`), their union is the polygon of the inner
    offset curve and the outer one reversed. Its edges are the quads' outer edges,
    with the same end points in the same order, so every row crosses them at the
    same abscissae and the same half-open rule keeps the same pixels; but a row
    gets one run per crossing pair instead of one per quad (the rounded tip's fan
    of ~30 wedges made the cluster zone ~5,000 runs, now ~300). The arc fields
    are NaN (``s0``, ``s1``): the zones need none, and the tip's comes from its
    angle.

    Returns
    -------
    As :func:`_strip_spans`.
    """
    k_v = pts.shape[0]
    nv = 2 * k_v
    pu = np.empty(nv)
    pr = np.empty(nv)
    for v in range(nv):
        idx = v if v < k_v else nv - 1 - v
        dist = d_in if v < k_v else d_out
        bx = pts[idx, 0] + dist * nrm[idx, 0]
        bz = pts[idx, 1] + dist * nrm[idx, 1]
        pu[v] = com_u + bx * cos_t + bz * sin_t
        pr[v] = com_r - bx * sin_t + bz * cos_t
    rmin = pr[0]
    rmax = pr[0]
    for v in range(1, nv):
        rmin = min(rmin, pr[v])
        rmax = max(rmax, pr[v])
    i0 = int(math.ceil(rmin))
    i1 = int(math.ceil(rmax)) - 1
    if circ_mode == CIRCLE_KEEP_INSIDE:
        i0 = max(i0, int(math.floor(circ_r - circ_rad)) - 1)
        i1 = min(i1, int(math.ceil(circ_r + circ_rad)) + 1)
    n_rows = max(i1 - i0 + 1, 0)
    # crossings of each row: counted, then filled (edge v -> v + 1 crosses row y when
    # y1 <= y < y2 or y2 <= y < y1, as in the quads)
    start = np.zeros(n_rows + 1, np.int64)
    for v in range(nv):
        y1, y2 = pr[v], pr[(v + 1) % nv]
        if y1 == y2:
            continue
        a = max(int(math.ceil(min(y1, y2))), i0)
        b = min(int(math.ceil(max(y1, y2))) - 1, i1)
        for i in range(a, b + 1):
            start[i - i0 + 1] += 1
    for q in range(n_rows):
        start[q + 1] += start[q]
    xs = np.empty(max(start[n_rows], 1))
    fill = start[:n_rows].copy()
    for v in range(nv):
        y1, y2 = pr[v], pr[(v + 1) % nv]
        if y1 == y2:
            continue
        x1, x2 = pu[v], pu[(v + 1) % nv]
        a = max(int(math.ceil(min(y1, y2))), i0)
        b = min(int(math.ceil(max(y1, y2))) - 1, i1)
        for i in range(a, b + 1):
            y = float(i)
            xs[fill[i - i0]] = x1 + (y - y1) * (x2 - x1) / (y2 - y1)
            fill[i - i0] += 1
    out = np.empty((max(start[n_rows], 1), SPAN_FIELDS))
    n = 0
    n_full = 0
    rad2 = circ_rad * circ_rad
    for q in range(n_rows):
        lo, hi = start[q], start[q + 1]
        for p in range(lo + 1, hi):              # insertion sort: a few crossings a row
            x = xs[p]
            t = p - 1
            while t >= lo and xs[t] > x:
                xs[t + 1] = xs[t]
                t -= 1
            xs[t + 1] = x
        for p in range(lo, hi - 1, 2):
            ja = int(math.ceil(xs[p]))
            jb = int(math.ceil(xs[p + 1])) - 1
            if jb < ja:
                continue
            n, n_full = _emit_row(out, n, n_full, i0 + q, ja, jb, 0.0, 0.0, np.nan, np.nan,
                                  circ_u, circ_r, rad2, circ_mode, row_lo, row_hi, col_lo,
                                  col_hi)
    box, n_px = _spans_box(out, n)
    return out[:n], n_full, box, n_px


@njit(cache=True, nogil=True)
def _spans_mask(spans, r0, c0, mask):
    """Set the spans' pixels in ``mask`` (origin r0, c0)."""
    for k in range(spans.shape[0]):
        i = int(spans[k, 0]) - r0
        for j in range(int(spans[k, 1]), int(spans[k, 2]) + 1):
            mask[i, j - c0] = True


@njit(cache=True, nogil=True)
def _spans_arc(spans, tip_u, tip_r, tip_scale, r0, c0, arc):
    """Write the spans' arc coordinates into ``arc`` (origin r0, c0)."""
    for k in range(spans.shape[0]):
        row = spans[k, 0]
        i = int(row) - r0
        for j in range(int(spans[k, 1]), int(spans[k, 2]) + 1):
            arc[i, j - c0] = _arc_at(spans, k, j, row, tip_u, tip_r, tip_scale)


@njit(cache=True, nogil=True, inline="always")
def _arc_at(spans, k, j, row, tip_u, tip_r, tip_scale):
    """Arc coordinate [px] of pixel (row, j) of span k (angle mode when tip_scale > 0)."""
    if tip_scale > 0:
        ang = math.atan2(row - tip_r, j - tip_u) + 0.5 * math.pi
        if ang < 0:
            ang += 2 * math.pi
        return ang * tip_scale
    t = spans[k, 3] + j * spans[k, 4]
    t = min(max(t, 0.0), 1.0)
    return spans[k, 5] + t * (spans[k, 6] - spans[k, 5])


@njit(cache=True, nogil=True)
def _spans_count(spans, img, r0, c0):
    """Number of true pixels of the bool image ``img`` (origin r0, c0) on the spans."""
    n = 0
    for k in range(spans.shape[0]):
        i = int(spans[k, 0]) - r0
        for j in range(int(spans[k, 1]) - c0, int(spans[k, 2]) - c0 + 1):
            if img[i, j]:
                n += 1
    return n


# --------------------------------------------------------------------------- geometry

def _segment_normals(poly: np.ndarray) -> np.ndarray:
    """Outward unit normals of the segments of an open polyline (outline orientation)."""
    t = np.diff(poly, axis=0)
    length = np.hypot(t[:, 0], t[:, 1])
    return np.stack([-t[:, 1], t[:, 0]], axis=1) / length[:, None]


def _thin(poly: np.ndarray) -> np.ndarray:
    """Drop vertices that lie within :data:`STRIP_TOLERANCE_PX` of the chords (Douglas-Peucker)."""
    if len(poly) <= 2:
        return poly
    keep = cv2.approxPolyDP(poly.astype(np.float32).reshape(-1, 1, 2), STRIP_TOLERANCE_PX, False)
    # approxPolyDP keeps a subset of the input points: map back to full precision
    kept = keep.reshape(-1, 2).astype(float)
    idx = [int(np.argmin(np.hypot(*(poly - p).T))) for p in kept]
    idx = sorted(set(idx) | {0, len(poly) - 1})
    return poly[idx]


def _miter_turn_for(offset_px: float) -> float:
    """Largest turn [rad] mitred for a strip offset up to ``offset_px`` (at least the default).

    A miter of a turn ``a`` overshoots the offset ``d`` by ``d (1 / cos(a / 2) - 1)``,
    kept within :data:`MITER_TOLERANCE_PX`.
    """
    d = max(float(offset_px), 1e-9)
    turn = 2.0 * math.acos(1.0 / (1.0 + MITER_TOLERANCE_PX / d))
    return max(MAX_MITER_TURN_RAD, turn)


def _with_round_joins(poly: np.ndarray, max_turn_rad: float = MAX_MITER_TURN_RAD):
    """Polyline vertices, per-vertex offset directions and arc lengths, round at sharp turns.

    Each vertex gets the miter of its two segments' normals (scaled so the offset
    keeps its distance from both segments); the ends get their segment's normal.
    Where the normal turns by more than ``max_turn_rad`` (default
    :data:`MAX_MITER_TURN_RAD`) the vertex is
    repeated with unit normals fanning between the two segments' (zero-length
    segments), so large offsets stay round instead of mitred.

    Returns
    -------
    pts : ndarray (K, 2), normals : ndarray (K, 2), arc : ndarray (K,)
    """
    nrm = _segment_normals(poly)
    seg_len = np.hypot(*np.diff(poly, axis=0).T)
    cum = np.concatenate([[0.0], np.cumsum(seg_len)])
    pts, nv, arc = [poly[0]], [nrm[0]], [0.0]
    for i in range(1, len(poly) - 1):
        a, b = nrm[i - 1], nrm[i]
        turn = math.atan2(a[0] * b[1] - a[1] * b[0], float(a @ b))
        if abs(turn) > max_turn_rad:
            n_fan = int(math.ceil(abs(turn) / max_turn_rad))
            ang0 = math.atan2(a[1], a[0])
            for k in range(n_fan + 1):
                ang = ang0 + turn * k / n_fan
                pts.append(poly[i])
                nv.append(np.array([math.cos(ang), math.sin(ang)]))
                arc.append(cum[i])
        else:
            mid = (a + b) / np.hypot(*(a + b))
            pts.append(poly[i])
            nv.append(mid / float(mid @ a))
            arc.append(cum[i])
    pts.append(poly[-1]); nv.append(nrm[-1]); arc.append(cum[-1])
    return np.array(pts), np.array(nv), np.array(arc)


class _Strip:
    """A piece of the outline (body frame, px) with vertex offset directions."""

    def __init__(self, poly_px: np.ndarray, max_turn_rad: float = MAX_MITER_TURN_RAD):
        poly_px = _thin(poly_px)
        pts, normals, arc = _with_round_joins(poly_px, max_turn_rad)
        self.pts = np.ascontiguousarray(pts, float)
        self.normals = np.ascontiguousarray(normals, float)
        self.arc = np.ascontiguousarray(arc, float)
        self.length_px = float(self.arc[-1])
        nrm = _segment_normals(poly_px)
        seg_len = np.hypot(*np.diff(poly_px, axis=0).T)
        cum = np.concatenate([[0.0], np.cumsum(seg_len)])
        centres = np.arange(max(1, int(math.ceil(self.length_px)))) + 0.5
        idx = np.clip(np.searchsorted(cum, centres, side="right") - 1, 0, len(nrm) - 1)
        #: outward normal at 1-px arc bins, body frame
        self.bin_normals = nrm[idx]
        #: the outline turns one way only, so that its outward normals diverge: the
        #: strip's quads then tile it for any outward offsets, and it can be
        #: scan-converted as one polygon (:func:`_strip_polygon_spans`)
        self.convex = _normals_diverge(self.normals)

    def spans(self, cos_t, sin_t, com_u, com_r, d_in, d_out, circle, clip, arc=True):
        """Spans of the strip between offsets ``d_in`` and ``d_out`` (see ``_strip_spans``).

        ``arc=False``: the spans need no arc coordinate, so a convex strip offset
        outwards is scan-converted as one polygon (the same pixels in far fewer runs).
        """
        if not arc and self.convex and d_in >= 0 and d_out >= d_in:
            return _strip_polygon_spans(self.pts, self.normals, cos_t, sin_t, com_u, com_r,
                                        float(d_in), float(d_out), *circle, *clip)
        return _strip_spans(self.pts, self.normals, self.arc, cos_t, sin_t, com_u, com_r,
                            float(d_in), float(d_out), *circle, *clip)


#: Tolerance on the turn of consecutive offset directions [rad] for a strip to count as
#: turning one way (straight runs turn by rounding error only).
CONVEX_TURN_TOLERANCE_RAD = 1.0e-9


def _normals_diverge(normals: np.ndarray) -> bool:
    """True when consecutive offset directions turn one way, the way that makes them diverge.

    With the outline's orientation (normals ``(-t_r, t_u)`` of the tangent ``t``),
    normals that turn clockwise (negative cross products) point away from the
    centre of curvature, so the outward offsets of the outline never cross; the
    total turn must stay below a full turn.
    """
    a, b = normals[:-1], normals[1:]
    turn = np.arctan2(a[:, 0] * b[:, 1] - a[:, 1] * b[:, 0], np.sum(a * b, axis=1))
    return bool(np.all(turn <= CONVEX_TURN_TOLERANCE_RAD)
                and -turn.sum() < 2.0 * math.pi - CONVEX_TURN_TOLERANCE_RAD)


class Region:
    """One region on one frame; unpacks as ``(rows, cols, mask)``.

    Attributes
    ----------
    name : str
    spans : ndarray (n, SPAN_FIELDS)
        Pixel runs of the region inside the frame (minus a 1-px border).
    rows, cols : slice
        Bounding box of the spans in the frame.
    full_px : int
        Pixels the region has without the frame's clipping.
    n_px : int
        Pixels inside the frame.
    arc_normals : ndarray (n_bins, 2) or None
        Outward unit normal (u, r) of the outline at arc bins ``[k, k + 1)`` px, for the
        side bands; ``None`` for the tip (its force is taken as vertical, SPEC.md)
        and for the zones.
    tip_uv : tuple or None
        Tip point (u, r) [px] and the arc scale [px/rad] for the tip's angle
        coordinate; ``None`` for the strips.
    split : tuple or None
        The nose band (:data:`NOSE_REGION`) only: arc coordinate of the apex [px],
        1.0 when the arc runs from the left half to the right one (else 0.0), and
        the tip window's half-length [px] (0 for a nose without a tip).
    """

    __slots__ = ("name", "spans", "rows", "cols", "full_px", "n_px", "_normals",
                 "tip_uv", "_mask", "split")

    def __init__(self, name, spans, full_px, box, n_px, arc_normals=None, tip_uv=None,
                 split=None):
        self.name = name
        self.spans = spans
        self.full_px = int(full_px)
        self.n_px = int(n_px)
        self.rows, self.cols = slice(int(box[0]), int(box[1])), slice(int(box[2]), int(box[3]))
        self._normals = arc_normals      # (body normals, cos, sin), rotated on use
        self.tip_uv = tip_uv
        #: the nose band only: (apex arc [px], left first (1.0) or right first (0.0),
        #: tip window half-length [px], 0 without a tip)
        self.split = split
        self._mask = None

    @property
    def arc_normals(self):
        """Outward unit normals (u, r) at 1-px arc bins, world frame (None if not a side)."""
        if self._normals is None:
            return None
        if isinstance(self._normals, tuple):
            body, c, s = self._normals
            self._normals = body @ np.array([[c, s], [-s, c]]).T
        return self._normals

    @property
    def mask(self) -> np.ndarray:
        """Boolean mask over the bounding box (made on first use)."""
        if self._mask is None:
            m = np.zeros((self.rows.stop - self.rows.start, self.cols.stop - self.cols.start),
                         np.bool_)
            if self.n_px:
                _spans_mask(self.spans, self.rows.start, self.cols.start, m)
            self._mask = m
        return self._mask

    def arc(self) -> np.ndarray:
        """Arc coordinate [px] over the bounding box (NaN outside the region)."""
        a = np.full(self.mask.shape, np.nan)
        if self.n_px:
            tu, tr, sc = self.tip_uv if self.tip_uv is not None else (0.0, 0.0, 0.0)
            _spans_arc(self.spans, tu, tr, sc, self.rows.start, self.cols.start, a)
        return a

    @property
    def coverage(self) -> float:
        """Fraction of the region inside the frame (NaN for a region of no pixels)."""
        return self.n_px / self.full_px if self.full_px else float("nan")

    def count(self, image: np.ndarray, origin=(0, 0)) -> int:
        """Number of true pixels of a boolean window ``image`` (top-left at ``origin``) here.

        Raises
        ------
        ValueError
            When the window does not cover the region.
        """
        if not self.n_px:
            return 0
        _check_covers(self, image.shape, origin, halo=0)
        return int(_spans_count(self.spans, image, int(origin[0]), int(origin[1])))

    def __iter__(self):
        return iter((self.rows, self.cols, self.mask))

    def __len__(self):
        return 3

    def __getitem__(self, i):
        return (self.rows, self.cols, self.mask)[i]

    def __repr__(self):
        return (f"Region({self.name!r}, rows={self.rows.start}:{self.rows.stop}, "
                f"cols={self.cols.start}:{self.cols.stop}, n_px={self.n_px}, "
                f"full_px={self.full_px})")


def _check_covers(region: Region, shape, origin, halo: int):
    r0, c0 = int(origin[0]), int(origin[1])
    if (region.rows.start - halo < r0 or region.cols.start - halo < c0
            or region.rows.stop + halo > r0 + shape[0] or region.cols.stop + halo > c0 + shape[1]):
        raise ValueError(f"window at {origin} of shape {tuple(shape)} does not cover region "
                         f"{region!r} with a {halo}-px halo")


class RegionTemplate:
    """Everything about the regions that does not change from frame to frame.

    Parameters
    ----------
    geom : IntruderGeometry
    m_per_px : float
        Scale [m/px].
    grain_diameter_m : float
        Mean grain diameter d [m].
    margin_px : float
        Gap between the outline and the regions [px].
    """

    def __init__(self, geom: IntruderGeometry, m_per_px: float, grain_diameter_m: float,
                 margin_px: float = DEFAULT_MARGIN_PX):
        self.geom = geom
        self.m_per_px = float(m_per_px)
        self.grain_px = float(grain_diameter_m) / self.m_per_px
        self.margin_px = float(margin_px)
        self.band_px = BAND_WIDTH_GRAINS * self.grain_px
        self.tip_radius_px = TIP_RADIUS_GRAINS * self.grain_px
        self.edge_px = EDGE_WIDTH_GRAINS * self.grain_px
        self.cluster_px = CLUSTER_DEPTH_HALF_WIDTHS * geom.width_m / 2.0 / self.m_per_px
        outline = geom.outline_body / self.m_per_px
        sec = geom.outline_section
        n_nose = int(np.flatnonzero(sec == SECTION_TAIL)[0])   # the nose segments come first
        self.nose = _Strip(outline[:n_nose + 1])
        # the force band, offset no further than margin + band: coarser joins
        self.band = _Strip(outline[:n_nose + 1],
                           _miter_turn_for(self.margin_px + self.band_px))
        self.sides = {}
        for name, code in (("left", SECTION_LEFT), ("right", SECTION_RIGHT)):
            seg = np.flatnonzero(sec[:n_nose] == code)
            self.sides[name] = _Strip(outline[seg[0]:seg[-1] + 2])
        self.has_tip = geom.has_tip
        self.tip_px = geom.tip_body / self.m_per_px
        self._tip_xz = (float(self.tip_px[0]), float(self.tip_px[1]))
        # the nose band's split: the arc where the outline crosses the symmetry axis
        # (x = 0: the apex, the pole of a round nose, the middle of a flat bottom)
        npts = self.nose.pts
        k = int(np.flatnonzero(np.diff(np.sign(npts[:, 0])) != 0)[0])
        x0, x1 = npts[k, 0], npts[k + 1, 0]
        t = 0.0 if x1 == x0 else float(-x0 / (x1 - x0))
        apex_arc = float(self.nose.arc[k] + t * (self.nose.arc[k + 1] - self.nose.arc[k]))
        self.nose_split = (apex_arc, 1.0 if npts[0, 0] < 0 else 0.0,
                           TIP_HALF_WINDOW_GRAINS * self.grain_px if self.has_tip else 0.0)

    def place(self, u_px: float, r_px: float, theta_rad: float, frame_shape, names=None,
              surface_row: float | None = None) -> dict:
        """Regions on one frame.

        Parameters
        ----------
        u_px, r_px : float
            Centre of mass (column, row) [px].
        theta_rad : float
            Tilt (SPEC sign).
        frame_shape : tuple (H, W)
        names : iterable of str, optional
            Regions to build (default: left, right, tip (if any), edge, cluster); the
            nose band ``nose`` comes with any of left, right or tip.
        surface_row : float, optional
            Bed surface row: only pixels whose centre lies at least half a pixel below
            it are kept (above the bed, the lit background and the falling intruder of
            the static scene are no photoelastic signal).

        Returns
        -------
        dict of str -> Region
            Empty when the pose is not finite.
        """
        if not (math.isfinite(u_px) and math.isfinite(r_px) and math.isfinite(theta_rad)):
            return {}
        if names is None:
            names = ALL_REGIONS
        theta = float(theta_rad)
        cos_t, sin_t = math.cos(theta), math.sin(theta)
        cu, cr = float(u_px), float(r_px)
        h, w = int(frame_shape[0]), int(frame_shape[1])
        top = 1 if surface_row is None else max(1, int(math.ceil(float(surface_row) + 0.5)))
        clip = (top, h - 2, 1, w - 2)
        frame = (cos_t, sin_t, cu, cr)
        m = self.margin_px
        if self.has_tip:
            bx, bz = self._tip_xz
            tu = cu + bx * cos_t + bz * sin_t
            tr = cr - bx * sin_t + bz * cos_t
        names = list(names)
        if NOSE_REGION not in names and any(n in FORCE_REGIONS for n in names):
            names.append(NOSE_REGION)        # the force regions are measured on the nose band
        out = {}
        for name in names:
            if name in ("left", "right"):
                strip = self.sides[name]
                circ = ((tu, tr, self.tip_radius_px, CIRCLE_CUT_OUT) if self.has_tip
                        else (0.0, 0.0, 0.0, CIRCLE_NONE))
                res = strip.spans(*frame, m, m + self.band_px, circ, clip)
                out[name] = Region(name, *res, arc_normals=(strip.bin_normals, cos_t, sin_t))
            elif name == "tip":
                if not self.has_tip:
                    continue
                # within one tip radius of the tip and outside the outline plus margin:
                # the nose strip from the margin out to two radii, cut to the disk
                res = self.nose.spans(*frame, m, m + 2.0 * self.tip_radius_px,
                                      (tu, tr, self.tip_radius_px, CIRCLE_KEEP_INSIDE), clip)
                out[name] = Region(name, *res, tip_uv=(tu, tr, TIP_ARC_RADIUS_FRACTION
                                                         * self.tip_radius_px))
            elif name == NOSE_REGION:
                res = self.band.spans(*frame, m, m + self.band_px, (0.0, 0.0, 0.0, CIRCLE_NONE),
                                      clip)
                out[name] = Region(name, *res, arc_normals=(self.band.bin_normals, cos_t, sin_t),
                                   split=self.nose_split)
            elif name in ZONE_REGIONS:
                depth = self.edge_px if name == "edge" else self.cluster_px
                res = self.nose.spans(*frame, m, m + depth, (0.0, 0.0, 0.0, CIRCLE_NONE), clip,
                                      arc=False)
                out[name] = Region(name, *res)
            else:
                raise ValueError(f"unknown region {name!r} (expected one of "
                                 f"{ALL_REGIONS + (NOSE_REGION,)})")
        return out


@lru_cache(maxsize=32)
def _template(intruder, max_segment_m, m_per_px, grain_diameter_m, margin_px):
    return RegionTemplate(IntruderGeometry(intruder, max_segment_m), m_per_px,
                          grain_diameter_m, margin_px)


def region_template(geom: IntruderGeometry, m_per_px: float, grain_diameter_m: float,
                    margin_px: float = DEFAULT_MARGIN_PX) -> RegionTemplate:
    """The (cached) :class:`RegionTemplate` of an intruder at a scale."""
    return _template(geom.intruder, geom.max_segment_m, float(m_per_px),
                     float(grain_diameter_m), float(margin_px))


def regions_for_frame(geom: IntruderGeometry, u_px: float, r_px: float, theta: float,
                      m_per_px: float, grain_diameter_m: float, frame_shape, *,
                      margin_px: float = DEFAULT_MARGIN_PX, names=None,
                      surface_row: float | None = None) -> dict:
    """Regions on one frame from the pose (see the module docstring).

    Parameters
    ----------
    geom : IntruderGeometry
    u_px, r_px : float
        Centre of mass, column and row [px].
    theta : float
        Tilt [rad] (SPEC sign).
    m_per_px : float
        Scale [m/px].
    grain_diameter_m : float
        Mean grain diameter d [m].
    frame_shape : tuple (H, W)
    margin_px : float
        Gap between the outline and the regions [px].
    names : iterable of str, optional
        Subset of ``left, right, tip, nose, edge, cluster`` (default all; ``tip`` is only
        made for triangles with s > 0; ``nose`` comes with any of the force regions).
    surface_row : float, optional
        Bed surface row; pixels above the bed are left out (see
        :meth:`RegionTemplate.place`).

    Returns
    -------
    dict of str -> Region
        Each unpacks as ``(rows slice, cols slice, bool mask)``; empty when the
        pose is NaN.
    """
    tpl = region_template(geom, m_per_px, grain_diameter_m, margin_px)
    return tpl.place(u_px, r_px, theta, frame_shape, names, surface_row)


def union_window(regions, frame_shape, halo: int = 1) -> tuple[slice, slice]:
    """Smallest frame window holding every region's box plus ``halo`` pixels around it.

    Parameters
    ----------
    regions : dict of str -> Region, or iterable of Region
    frame_shape : tuple (H, W)
    halo : int
        Pixels around the boxes (1 for the G^2 stencil).

    Returns
    -------
    (rows, cols) : tuple of slice
        Empty slices when no region has pixels.
    """
    regs = regions.values() if isinstance(regions, dict) else regions
    boxes = [(r.rows.start, r.rows.stop, r.cols.start, r.cols.stop) for r in regs if r.n_px]
    if not boxes:
        return slice(0, 0), slice(0, 0)
    b = np.array(boxes)
    h, w = int(frame_shape[0]), int(frame_shape[1])
    return (slice(max(int(b[:, 0].min()) - halo, 0), min(int(b[:, 1].max()) + halo, h)),
            slice(max(int(b[:, 2].min()) - halo, 0), min(int(b[:, 3].max()) + halo, w)))

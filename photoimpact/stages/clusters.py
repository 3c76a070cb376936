"""Cluster size: the paper's bright-pixel estimate of how many grains a collision involves.

Clark, Petersen & Behringer (Sec. II A, Fig. "clustersize"): "we divide the
total number of bright pixels beneath the intruder (1.5 intruder radii from the
bottom edge) by the total number of bright pixels within one particle diameter
from the bottom edge of the intruder, using only image frames where at least one
particle (about 50 pixels) is bright at the intruder edge". A pixel is bright when
it exceeds the local background by ``bright_threshold`` (10 %,
:func:`photoimpact.stages.flatten.bright_mask`). The two zones are the ``cluster``
and ``edge`` regions of :mod:`photoimpact.regions`; the edge zone holds about one
grain of every chain touching the nose, so the ratio counts grains per chain.

The paper's minimum of 50 bright edge pixels is one grain's worth at ~10 px per
grain diameter; :func:`min_edge_px` scales it with the resolution, as the area of a
grain in pixels.

Speed
-----
:func:`count_zones` places both zones on every frame of a chunk and counts their
bright pixels in one compiled pass: the zones are scan-converted as one polygon
each (:func:`photoimpact.regions._strip_polygon_spans`: one run per row, where
the strip's quads of the rounded tip gave ~5,000), and for integer frames the
bright test ``frame > static + threshold * illumination`` is made against a
precomputed integer level (:func:`bright_levels`; exact, since an integer exceeds a
real number exactly when it exceeds its floor), so each pixel costs one load of
the frame and one of the level.
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit

from ..regions import (CIRCLE_NONE, _strip_polygon_spans, _strip_spans, default_margin_px,
                       region_template)
from .flatten import _read_only

#: Bright edge pixels a frame needs to qualify, at the paper's resolution (Sec. II A).
PAPER_MIN_EDGE_PX = 50.0
#: The paper's resolution: about 10 px per grain diameter (Sec. III A).
PAPER_PX_PER_GRAIN = 10.0


def min_edge_px(grain_diameter_m: float, m_per_px: float, *,
                paper_min_px: float = PAPER_MIN_EDGE_PX,
                paper_px_per_grain: float = PAPER_PX_PER_GRAIN) -> float:
    """Bright edge pixels for a frame to qualify: one grain's worth at this resolution.

    Parameters
    ----------
    grain_diameter_m : float
        Mean grain diameter d [m].
    m_per_px : float
        Scale [m/px].
    paper_min_px, paper_px_per_grain : float
        The paper's 50 px at ~10 px per grain.

    Returns
    -------
    float
        ``paper_min_px * (d / m_per_px / paper_px_per_grain)^2``.
    """
    px_per_grain = grain_diameter_m / m_per_px
    return float(paper_min_px * (px_per_grain / paper_px_per_grain) ** 2)


def bright_counts(bright: np.ndarray, regions: dict, origin=(0, 0)) -> tuple[int, int]:
    """Bright pixels in the ``cluster`` and ``edge`` zones.

    Parameters
    ----------
    bright : ndarray of bool, shape (h, w)
        Bright-pixel window (:func:`photoimpact.stages.flatten.bright_mask`) holding
        both zones' boxes, top-left at frame pixel ``origin``.
    regions : dict of str -> Region
        With ``cluster`` and ``edge`` (:func:`photoimpact.regions.regions_for_frame`).
    origin : (int, int)
        Frame (row, col) of ``bright[0, 0]``.

    Returns
    -------
    (n_cluster, n_edge) : tuple of int
    """
    return (regions["cluster"].count(bright, origin), regions["edge"].count(bright, origin))


def cluster_size(bright: np.ndarray, regions: dict, min_edge_px: float,
                 origin=(0, 0)) -> float:
    """The paper's cluster-size estimate of one frame (module docstring).

    Parameters
    ----------
    bright : ndarray of bool, shape (h, w)
        Bright-pixel window holding the ``cluster`` and ``edge`` zones, top-left at
        frame pixel ``origin``.
    regions : dict of str -> Region
        From :func:`photoimpact.regions.regions_for_frame` (``cluster`` and ``edge``).
    min_edge_px : float
        Fewest bright edge pixels for the frame to qualify (:func:`min_edge_px`).
    origin : (int, int)
        Frame (row, col) of ``bright[0, 0]``.

    Returns
    -------
    float
        Bright pixels of the cluster zone over those of the edge zone [grains];
        NaN when the frame does not qualify (or a zone is missing).
    """
    if "cluster" not in regions or "edge" not in regions:
        return float("nan")
    n_cluster, n_edge = bright_counts(bright, regions, origin)
    if n_edge < min_edge_px or n_edge == 0:
        return float("nan")
    return n_cluster / n_edge


def mean_cluster_size(sizes) -> float:
    """Mean over the qualifying frames (NaN when none qualifies)."""
    s = np.asarray(sizes, float)
    s = s[np.isfinite(s)]
    return float(s.mean()) if len(s) else math.nan


def frame_cluster_sizes(frames, u_px, r_px, theta_rad, *, geom, m_per_px: float,
                        grain_diameter_m: float, background, bright_threshold: float,
                        margin_px: float | None = None, min_edge: float | None = None,
                        surface_row: float | None = None) -> np.ndarray:
    """Cluster size of each frame of a run of frames (NaN where a frame does not qualify).

    The zones are placed from each pose and their bright pixels counted in one
    compiled pass (:func:`photoimpact.stages.g2.measure_chunk`).

    Parameters
    ----------
    frames : sequence of ndarray (H, W)
    u_px, r_px, theta_rad : array_like
        Pose of each frame.
    geom : IntruderGeometry
    m_per_px, grain_diameter_m : float
    background : photoimpact.stages.flatten.Background
    bright_threshold : float
        ``photoelastic.bright_threshold``.
    margin_px : float, optional
        Gap between the outline and the zones.
    min_edge : float, optional
        Default :func:`min_edge_px` at this resolution.
    surface_row : float, optional
        Bed surface row: zone pixels above the bed are left out (there the static
        scene may still hold the falling intruder, which would count as bright).

    Returns
    -------
    ndarray
    """
    mn = min_edge_px(grain_diameter_m, m_per_px) if min_edge is None else float(min_edge)
    n_cluster, n_edge = count_zones(np.asarray(frames), u_px, r_px, theta_rad, geom=geom,
                                    m_per_px=m_per_px, grain_diameter_m=grain_diameter_m,
                                    background=background, bright_threshold=bright_threshold,
                                    surface_row=surface_row, margin_px=margin_px)
    return sizes_from_counts(n_cluster, n_edge, mn)


def sizes_from_counts(n_cluster, n_edge, min_edge: float) -> np.ndarray:
    """Cluster sizes from bright-pixel counts (:func:`photoimpact.stages.g2.measure_chunk`).

    Parameters
    ----------
    n_cluster, n_edge : array_like
        Bright pixels in the cluster and edge zones of each frame (NaN: not measured).
    min_edge : float
        Fewest bright edge pixels for a frame to qualify.

    Returns
    -------
    ndarray
        NaN where a frame does not qualify.
    """
    nc = np.asarray(n_cluster, float)
    ne = np.asarray(n_edge, float)
    ok = np.isfinite(ne) & (ne >= min_edge) & (ne > 0)
    out = np.full(nc.shape, np.nan)
    out[ok] = nc[ok] / ne[ok]
    return out


# --------------------------------------------------------------------------- compiled pass

#: Integer frames whose bright test goes through an integer level (:func:`bright_levels`):
#: at most 16 bits, so that every pixel value compares exactly with an int32 level.
LEVEL_MAX_ITEMSIZE = 2
_INT32_LO, _INT32_HI = -2.0 ** 31, 2.0 ** 31 - 1.0


@njit(cache=True, nogil=True)
def _levels_kernel(static, illum, thr, out):
    h, w = static.shape
    for i in range(h):
        for j in range(w):
            t = static[i, j] + thr * illum[i, j]      # flatten's bright test, in float32
            if t != t:
                out[i, j] = 2 ** 31 - 1               # NaN: never bright
            else:
                out[i, j] = int(math.floor(min(max(t, _INT32_LO), _INT32_HI)))


def bright_levels(background, bright_threshold: float) -> np.ndarray:
    """Integer bright levels: an integer pixel ``f`` is bright exactly when ``f > level``.

    ``level = floor(static + threshold * illumination)``, evaluated in float32 as
    :func:`photoimpact.stages.flatten.bright_mask` does (an integer exceeds a
    real number exactly when it exceeds its floor), clipped to int32.

    Parameters
    ----------
    background : photoimpact.stages.flatten.Background
    bright_threshold : float
        ``photoelastic.bright_threshold``.

    Returns
    -------
    ndarray (H, W)
        uint16 when no level is negative (exact for frames of at most 16 bits), else
        int32.
    """
    out = np.empty(background.static.shape, np.int32)
    _levels_kernel(background.static, background.illumination, np.float32(bright_threshold),
                   out)
    if out.size and out.min() >= 0:
        # (a physical background: static >= 0, illumination > 0) half the bytes to read;
        # a level at or above 65535 stays exact (no 16-bit pixel exceeds it)
        return np.minimum(out, np.iinfo(np.uint16).max).astype(np.uint16)
    return out


@njit(cache=True, nogil=True)
def _count_above(frames, k, spans, level):
    """Pixels of frame ``k`` on the spans above their integer level.

    Each run is read with unsigned indices, which the compiler vectorises as it does
    contiguous row slices (three times faster than signed indices, whose wrap-around
    check it cannot vectorise), without a slice's cost (~13 ns, two per run).
    """
    n = 0
    uk = np.uint64(k)
    for q in range(spans.shape[0]):
        i = np.uint64(spans[q, 0])
        j0 = np.uint64(spans[q, 1])
        j1 = np.uint64(spans[q, 2]) + np.uint64(1)
        for j in range(j0, j1):
            if frames[uk, i, j] > level[i, j]:
                n += 1
    return n


@njit(cache=True, nogil=True)
def _zone_spans(pts, nrm, arc, polygon, c, s, u, r, d_in, d_out, clip):
    if polygon:
        return _strip_polygon_spans(pts, nrm, c, s, u, r, d_in, d_out, 0.0, 0.0, 0.0,
                                    CIRCLE_NONE, clip[0], clip[1], clip[2], clip[3])
    return _strip_spans(pts, nrm, arc, c, s, u, r, d_in, d_out, 0.0, 0.0, 0.0, CIRCLE_NONE,
                        clip[0], clip[1], clip[2], clip[3])


@njit(cache=True, nogil=True)
def _bright_on_spans(frames, k, spans, static, illum, thr):
    """Bright pixels of frame ``k`` on the spans.

    The test is :func:`photoimpact.stages.flatten.bright_mask`'s (``_bright_c``),
    written out here so that only the spans' pixels are read, with no window to
    fill and count (``tests/test_clusters.py`` checks the counts against
    ``bright_mask``). Each span is read with unsigned indices, as in
    :func:`_count_above`.
    """
    n = 0
    uk = np.uint64(k)
    for q in range(spans.shape[0]):
        i = np.uint64(spans[q, 0])
        j0 = np.uint64(spans[q, 1])
        j1 = np.uint64(spans[q, 2]) + np.uint64(1)
        for j in range(j0, j1):
            if np.float32(frames[uk, i, j]) > static[i, j] + thr * illum[i, j]:
                n += 1
    return n


@njit(cache=True, nogil=True)
def _zones_kernel(frames, u, r, th, pts, nrm, arc, polygon, margin, edge_depth, cluster_depth,
                  clip, level, use_level, static, illum, thr, min_edge, out):
    """Bright pixels of the cluster (``out[k, 0]``) and edge (``out[k, 1]``) zones of each frame.

    NaN where not measured; with ``min_edge >= 0`` the cluster zone is built and
    counted only on frames whose edge zone has at least ``min_edge`` (and at least
    one) bright pixels.
    """
    for k in range(u.shape[0]):
        out[k, 0] = np.nan
        out[k, 1] = np.nan
        if not (math.isfinite(u[k]) and math.isfinite(r[k]) and math.isfinite(th[k])):
            continue
        c, s = math.cos(th[k]), math.sin(th[k])
        se, fe, be, npe = _zone_spans(pts, nrm, arc, polygon, c, s, u[k], r[k], margin,
                                      margin + edge_depth, clip)
        n_edge = 0
        if npe:
            n_edge = (_count_above(frames, k, se, level) if use_level
                      else _bright_on_spans(frames, k, se, static, illum, thr))
        if min_edge >= 0 and (n_edge < min_edge or n_edge == 0):
            out[k, 1] = n_edge        # does not qualify: the cluster zone is not needed
            continue
        sc, fc, bc, npc = _zone_spans(pts, nrm, arc, polygon, c, s, u[k], r[k], margin,
                                      margin + cluster_depth, clip)
        if npe or npc:
            n_cl = 0
            if npc:
                n_cl = (_count_above(frames, k, sc, level) if use_level
                        else _bright_on_spans(frames, k, sc, static, illum, thr))
            out[k, 0] = n_cl
            out[k, 1] = n_edge


def count_zones(frames, u_px, r_px, theta_rad, *, geom, m_per_px: float,
                grain_diameter_m: float, background, bright_threshold: float,
                surface_row: float | None = None, margin_px: float | None = None,
                min_edge_px: float | None = None, levels: np.ndarray | None = None
                ) -> tuple[np.ndarray, np.ndarray]:
    """Bright pixels of the cluster and edge zones of a chunk of frames, in one compiled pass.

    The zones are those of :meth:`photoimpact.regions.RegionTemplate.place` and a
    pixel is bright as in :func:`photoimpact.stages.flatten.bright_mask` (the
    tests check both, pixel for pixel).

    Parameters
    ----------
    frames : ndarray, shape (n, H, W)
    u_px, r_px, theta_rad : array_like (n,)
        Pose of each frame (NaN: nothing measured).
    geom : IntruderGeometry
    m_per_px, grain_diameter_m : float
        Scale [m/px] and mean grain diameter [m].
    background : photoimpact.stages.flatten.Background
    bright_threshold : float
        ``photoelastic.bright_threshold``.
    surface_row : float, optional
        Bed surface row: zone pixels above the bed are left out.
    margin_px : float, optional
        Gap between the outline and the zones (default: the appearance's).
    min_edge_px : float, optional
        Only frames with at least this many bright edge pixels get the cluster zone
        (the others get NaN there); default every frame.
    levels : ndarray (H, W), optional
        :func:`bright_levels` of this background and threshold, when the caller
        keeps them from chunk to chunk (integer frames only).

    Returns
    -------
    n_cluster, n_edge : ndarray (n,)
        NaN where not measured.
    """
    frames = _read_only(frames)          # one compiled signature per frame dtype
    if frames.ndim != 3:
        raise ValueError(f"frames must be (n, H, W), got {frames.shape}")
    counts = ZoneCounts(frames.shape[1:], frames.dtype, geom=geom, m_per_px=m_per_px,
                        grain_diameter_m=grain_diameter_m, background=background,
                        bright_threshold=bright_threshold, surface_row=surface_row,
                        margin_px=margin_px, min_edge_px=min_edge_px, levels=levels)
    return counts(frames, u_px, r_px, theta_rad)


class ZoneCounts:
    """:func:`count_zones`' compiled pass, its inputs fixed for a run prepared once.

    The zones' template, the integer bright levels and the clip box are made ready at
    construction (with :class:`photoimpact.stages.g2.ChunkForces`, preparing them for each
    16-frame chunk of a run cost ~60 us of Python more a chunk).

    Parameters
    ----------
    shape : tuple (H, W)
        Frame shape [px].
    dtype : numpy.dtype
        The frames' dtype (integer frames of at most :data:`LEVEL_MAX_ITEMSIZE` bytes
        are tested against integer levels).
    geom, m_per_px, grain_diameter_m, background, bright_threshold, surface_row, margin_px,
    min_edge_px, levels
        As in :func:`count_zones`.

    Calling it with ``(frames (n, H, W), u_px, r_px, theta_rad)`` returns
    ``(n_cluster, n_edge)``, as :func:`count_zones` does.
    """

    def __init__(self, shape, dtype, *, geom, m_per_px: float, grain_diameter_m: float,
                 background, bright_threshold: float, surface_row: float | None = None,
                 margin_px: float | None = None, min_edge_px: float | None = None,
                 levels: np.ndarray | None = None):
        h, w = (int(v) for v in shape)
        dtype = np.dtype(dtype)
        if margin_px is None:
            margin_px = default_margin_px(geom.intruder.appearance)
        tpl = region_template(geom, m_per_px, grain_diameter_m, margin_px)
        use_level = dtype.kind in "iu" and dtype.itemsize <= LEVEL_MAX_ITEMSIZE
        if use_level and levels is None:
            levels = bright_levels(background, bright_threshold)
        top = 1 if surface_row is None else max(1, int(math.ceil(float(surface_row) + 0.5)))
        clip = np.array([top, h - 2, 1, w - 2], np.int64)
        nose = tpl.nose
        self._tail = (nose.pts, nose.normals, nose.arc,
                      bool(nose.convex and tpl.margin_px >= 0), float(tpl.margin_px),
                      float(tpl.edge_px), float(tpl.cluster_px), clip,
                      levels if use_level else np.zeros((1, 1), np.int32), use_level,
                      background.static, background.illumination, np.float32(bright_threshold),
                      -1.0 if min_edge_px is None else float(min_edge_px))

    def __call__(self, frames, u_px, r_px, theta_rad) -> tuple[np.ndarray, np.ndarray]:
        frames = _read_only(frames)
        if frames.ndim != 3:
            raise ValueError(f"frames must be (n, H, W), got {frames.shape}")
        out = np.empty((frames.shape[0], 2))
        _zones_kernel(frames, np.ascontiguousarray(u_px, float),
                      np.ascontiguousarray(r_px, float),
                      np.ascontiguousarray(theta_rad, float), *self._tail, out)
        return out[:, 0].copy(), out[:, 1].copy()

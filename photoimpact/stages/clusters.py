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
"""

from __future__ import annotations

import math

import numpy as np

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
    from .g2 import measure_chunk

    mn = min_edge_px(grain_diameter_m, m_per_px) if min_edge is None else float(min_edge)
    m = measure_chunk(np.asarray(frames), u_px, r_px, theta_rad, geom=geom, m_per_px=m_per_px,
                      grain_diameter_m=grain_diameter_m, background=background,
                      bright_threshold=bright_threshold, surface_row=surface_row,
                      margin_px=margin_px)
    return sizes_from_counts(m["n_bright_cluster"], m["n_bright_edge"], mn)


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

"""The granular bed of the synthetic world: a random bidisperse packing of disks.

The lab's bed (Clark, Petersen & Behringer, Sec. III A) is a two-dimensional layer of
photoelastic disks of 4.3 mm and 6 mm diameter in about equal numbers. Here a packing
of that kind is built in pixel coordinates (u = column, r = row, pixel centres at
integers) below the bed surface, together with its contact graph, along which the
force chains of :mod:`photoimpact.synth.chains` run.

How it is built (fast: about 0.1 s for a 256 x 584 px frame at 0.5 mm/px):

1. grains are put on a jittered hexagonal lattice whose spacing gives the target
   packing fraction, each grain drawn small or large with equal probability;
2. the overlaps are relaxed away by repeated pairwise pushes (a quick
   soft-disk relaxation, pairs found with :class:`scipy.spatial.cKDTree`), with a
   flat wall at the bed surface so the top grains touch the surface line;
3. two grains are *in contact* when the gap between them is below
   ``CONTACT_GAP_FRACTION`` of the smaller radius.

The packing extends one large grain beyond the left, right and bottom edges of the
frame so that the bed continues out of view, as in the lab.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np
from scipy.spatial import cKDTree

#: Small grain diameter [m] (Clark et al., Sec. III A: 4.3 mm disks).
SMALL_DIAMETER_M = 4.3e-3
#: Large grain diameter [m] (Clark et al., Sec. III A: 6 mm disks).
LARGE_DIAMETER_M = 6.0e-3
#: Fraction of large grains ("approximately equal numbers of each size").
LARGE_FRACTION = 0.5
#: Target area fraction of the packing: dense random bidisperse disks jam near 0.84;
#: slightly below keeps overlaps removable while most grains stay in contact.
TARGET_PACKING_FRACTION = 0.82
#: Lattice jitter as a fraction of the lattice spacing (breaks the crystal order).
LATTICE_JITTER_FRACTION = 0.6
#: Relaxation stops once the largest overlap is below this fraction of the small radius
#: (5 % of 4.3 mm / 2 is 0.1 mm, a fifth of a pixel at 0.5 mm/px).
OVERLAP_TOLERANCE_FRACTION = 0.05
#: Most relaxation sweeps; the overlaps left after them are a few % of a radius.
MAX_RELAX_SWEEPS = 300
#: Fraction of each pair's overlap removed per sweep (0.8: fastest in trials, 0.5-1.2).
RELAX_STEP = 0.8
#: Verlet-list skin as a fraction of the small radius, and sweeps between rebuilds.
VERLET_SKIN_FRACTION = 0.3
VERLET_REBUILD_SWEEPS = 10
#: Two grains touch when their gap is below this fraction of the smaller radius.
CONTACT_GAP_FRACTION = 0.15


def _contact_graph(centers: np.ndarray, radii: np.ndarray,
                   gap_fraction: float) -> tuple[np.ndarray, np.ndarray]:
    """Contact graph in CSR form (``indptr``, ``indices``), neighbours sorted by index."""
    n = len(radii)
    if n < 2:
        return np.zeros(n + 1, np.int64), np.zeros(0, np.int64)
    tree = cKDTree(centers)
    reach = 2.0 * float(radii.max()) * (1.0 + gap_fraction)
    pairs = tree.query_pairs(reach, output_type="ndarray")
    if len(pairs):
        i, j = pairs[:, 0], pairs[:, 1]
        dist = np.hypot(*(centers[i] - centers[j]).T)
        gap = dist - radii[i] - radii[j]
        keep = gap < gap_fraction * np.minimum(radii[i], radii[j])
        i, j = i[keep], j[keep]
    else:
        i = j = np.zeros(0, np.int64)
    src = np.concatenate([i, j])
    dst = np.concatenate([j, i])
    order = np.lexsort((dst, src))
    src, dst = src[order], dst[order]
    indptr = np.zeros(n + 1, np.int64)
    np.add.at(indptr, src + 1, 1)
    return np.cumsum(indptr), dst.astype(np.int64)


@dataclass(frozen=True)
class Packing:
    """Grains of the bed, in pixel coordinates.

    Attributes
    ----------
    centers_px : ndarray, shape (N, 2)
        (u, r) of each grain centre [px].
    radii_px : ndarray, shape (N,)
        Grain radii [px].
    contact_indptr, contact_indices : ndarray of int
        Contact graph in CSR form: the neighbours of grain ``i`` are
        ``contact_indices[contact_indptr[i]:contact_indptr[i + 1]]``. Computed from
        the geometry (gap below ``CONTACT_GAP_FRACTION`` of the smaller radius) when
        not given, so a ``Packing(centers, radii)`` built by hand is complete.
    """

    centers_px: np.ndarray
    radii_px: np.ndarray
    contact_indptr: np.ndarray | None = field(default=None, repr=False)
    contact_indices: np.ndarray | None = field(default=None, repr=False)

    def __post_init__(self):
        centers = np.asarray(self.centers_px, dtype=np.float64).reshape(-1, 2)
        radii = np.asarray(self.radii_px, dtype=np.float64).reshape(-1)
        if len(centers) != len(radii):
            raise ValueError(f"centers_px has {len(centers)} rows but radii_px has {len(radii)}")
        object.__setattr__(self, "centers_px", centers)
        object.__setattr__(self, "radii_px", radii)
        if self.contact_indptr is None or self.contact_indices is None:
            indptr, indices = _contact_graph(centers, radii, CONTACT_GAP_FRACTION)
            object.__setattr__(self, "contact_indptr", indptr)
            object.__setattr__(self, "contact_indices", indices)

    def __len__(self) -> int:
        return len(self.radii_px)

    def neighbours(self, i: int) -> np.ndarray:
        """Indices of the grains in contact with grain ``i``."""
        return self.contact_indices[self.contact_indptr[i]:self.contact_indptr[i + 1]]

    @property
    def coordination(self) -> np.ndarray:
        """Number of contacts of each grain."""
        return np.diff(self.contact_indptr)

    def packing_fraction(self, u_range: tuple[float, float], r_range: tuple[float, float],
                         samples_per_px: int = 2) -> float:
        """Area fraction covered by grains in a window (sampled on a fine grid).

        Parameters
        ----------
        u_range, r_range : tuple of float
            Window [px], (low, high).
        samples_per_px : int
            Sampling points per pixel along each axis.
        """
        uu = np.arange(u_range[0], u_range[1], 1.0 / samples_per_px)
        rr = np.arange(r_range[0], r_range[1], 1.0 / samples_per_px)
        pts = np.stack(np.meshgrid(uu, rr), axis=-1).reshape(-1, 2)
        tree = cKDTree(self.centers_px)
        dist, idx = tree.query(pts, k=4)
        inside = dist < self.radii_px[np.minimum(idx, len(self) - 1)]
        return float(np.any(inside, axis=1).mean())


def make_packing(width_px: int, height_px: int, surface_row: float, m_per_px: float,
                 rng: np.random.Generator, *, d_small_m: float = SMALL_DIAMETER_M,
                 d_large_m: float = LARGE_DIAMETER_M,
                 large_fraction: float = LARGE_FRACTION,
                 packing_fraction: float = TARGET_PACKING_FRACTION) -> Packing:
    """A random dense bidisperse packing filling the frame below ``surface_row``.

    Parameters
    ----------
    width_px, height_px : int
        Frame size [px].
    surface_row : float
        Image row of the bed surface [px]; the top grains touch it.
    m_per_px : float
        Scale [m/px].
    rng : numpy.random.Generator
        Source of randomness (the packing is a deterministic function of its state).
    d_small_m, d_large_m : float
        Grain diameters [m].
    large_fraction : float
        Probability that a grain is large.
    packing_fraction : float
        Target area fraction.

    Returns
    -------
    Packing
        Grains whose centres lie within one large diameter outside the frame's
        left, right and bottom edges, and below the surface.
    """
    r_small = 0.5 * d_small_m / m_per_px
    r_large = 0.5 * d_large_m / m_per_px
    margin = 2.0 * r_large
    u0, u1 = -margin, width_px - 1 + margin
    r0, r1 = float(surface_row), height_px - 1 + margin
    if r1 - r0 < 2 * r_large:
        return Packing(np.zeros((0, 2)), np.zeros(0))
    mean_area = math.pi * ((1 - large_fraction) * r_small ** 2 + large_fraction * r_large ** 2)
    # hexagonal lattice: number density 2 / (sqrt(3) a^2) = packing_fraction / mean_area
    a = math.sqrt(2.0 * mean_area / (math.sqrt(3.0) * packing_fraction))
    dy = a * math.sqrt(3.0) / 2.0
    rows = np.arange(r0 + r_large, r1 - r_small * 0.5, dy)
    cols = np.arange(u0 + 0.5 * a, u1, a)
    uu, rr = np.meshgrid(cols, rows)
    uu = uu + 0.5 * a * (np.arange(len(rows)) % 2)[:, None]
    centers = np.stack([uu.ravel(), rr.ravel()], axis=1)
    centers = centers[centers[:, 0] < u1]
    n = len(centers)
    centers = centers + rng.uniform(-0.5, 0.5, size=(n, 2)) * (LATTICE_JITTER_FRACTION * a)
    radii = np.where(rng.random(n) < large_fraction, r_large, r_small)
    centers = _relax(centers, radii, (u0, u1), (r0, r1))
    return Packing(centers, radii)


def _relax(centers: np.ndarray, radii: np.ndarray, u_lim: tuple[float, float],
           r_lim: tuple[float, float]) -> np.ndarray:
    """Push overlapping disks apart until the overlaps are small.

    A hand-written relaxation because no library packs disks; it is the usual
    "overlap removal" step of packing generators: every overlapping pair moves apart
    along its line of centres by ``RELAX_STEP`` times its overlap, shared in inverse
    proportion to the grains' areas, and the box walls are hard (the top wall is the
    bed surface). Pairs come from a Verlet list (cKDTree, with a skin) rebuilt every
    ``VERLET_REBUILD_SWEEPS`` sweeps, so a sweep is a few vector operations.
    """
    c = centers.copy()
    n = len(c)
    area = radii ** 2
    tol = OVERLAP_TOLERANCE_FRACTION * float(radii.min())
    reach = 2.0 * float(radii.max()) + VERLET_SKIN_FRACTION * float(radii.min())
    lo = np.stack([u_lim[0] + radii, r_lim[0] + radii], axis=1)
    hi = np.stack([u_lim[1] - radii, r_lim[1] - radii], axis=1)
    c = np.clip(c, lo, hi)
    for sweep in range(MAX_RELAX_SWEEPS):
        if sweep % VERLET_REBUILD_SWEEPS == 0:
            pairs = cKDTree(c).query_pairs(reach, output_type="ndarray")
            if len(pairs) == 0:
                break
            i, j = pairs[:, 0], pairs[:, 1]
            share_i = area[j] / (area[i] + area[j])
            share_j = 1.0 - share_i
            contact = radii[i] + radii[j]
        d = c[j] - c[i]
        dist = np.hypot(d[:, 0], d[:, 1])
        overlap = contact - dist
        if overlap.max() < tol:
            break
        scale = RELAX_STEP * np.maximum(overlap, 0.0) / np.maximum(dist, 1e-9)
        for axis in (0, 1):
            push = scale * d[:, axis]
            c[:, axis] += (np.bincount(j, push * share_j, n) - np.bincount(i, push * share_i, n))
        c = np.clip(c, lo, hi)
    return c

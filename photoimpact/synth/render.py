"""What the high-speed camera sees: bed, force chains, intruder, light and noise.

The synthetic world (:mod:`photoimpact.synth`) decides where the intruder is and
which grains carry which load; this module turns that into 12-bit frames as the
lab's Photron camera records them (Clark, Petersen & Behringer, Sec. III A:
256 x 584 px, ~10 px per grain, 40 kHz).

A frame is composed in *radiance* units (camera counts [DN] at unit illumination,
without the dark offset), then passed through the camera:

1. the **static bed** (computed once): the lit region above the bed surface; below
   it the grains as dim disks (each with a slightly different level, as real disks
   leak a little light between crossed polarisers) on the dark gaps between them;
2. the **force chains**: every loaded grain adds its dark-field photoelastic light
   ``photo_dn * <sin^2(pi F S / F_sigma)>_pixel`` along its load axis
   (:mod:`photoimpact.synth.photoelastic`);
3. the **intruder**: its outline (from :class:`photoimpact.geometry.IntruderGeometry`,
   rounded tip included) with the exact area coverage of every pixel, averaged over
   the sub-exposure outlines (motion blur), composited over bed and chains
   (so the grains it hides are not seen) with its dark or bright level;
4. the **camera**: a slight Gaussian optical blur, a smooth uneven illumination
   field multiplying the radiance (what background flattening must remove), the
   dark offset, Poisson-Gaussian noise and 12-bit quantisation into ``uint16``.

Everything random is drawn from the renderer's seed (grain levels, illumination
field) or from the generator passed to :meth:`Renderer.render` (noise), so a seed
gives the same frames byte for byte.

Examples
--------
>>> import numpy as np
>>> from photoimpact.synth.bed import make_packing
>>> packing = make_packing(584, 256, 60.0, 5e-4, np.random.default_rng(1))
>>> r = Renderer(256, 584, packing, 60.0, Optics(), "dark", seed=1)
>>> frame = r.render([], np.zeros(0, int), np.zeros(0), np.zeros(0),
...                  np.random.default_rng(2))
>>> frame.dtype, frame.shape, int(frame.max()) <= 4095
(dtype('uint16'), (256, 584), True)
"""

from __future__ import annotations

import math
import os
import tempfile
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Iterable, Sequence

import cv2
import numpy as np
from numba import njit
from scipy.spatial import cKDTree

from .photoelastic import (F_SIGMA_N, REFERENCE_M_PER_PX, FringeSprites, draw_disks,
                           f_sigma_for_scale, grain_g2_curve)

__all__ = ["Optics", "Renderer", "CalibrationChains", "polygon_coverage", "write_tiff_stack",
           "grain_g2_curve", "illumination_field"]

#: Largest value of a 12-bit camera [DN] (the Photron SA5 records 12 bits).
MAX_DN_12BIT = 4095


@dataclass(frozen=True)
class Optics:
    """Optical and camera constants of the synthetic set-up.

    Levels are camera counts [DN] at unit illumination, without the dark offset.
    Their ratios follow the look of the lab's dark-field videos (a lit region above
    the bed, dim grains with darker gaps, bright fringes on loaded grains, a dark
    bronze intruder); their absolute values put the brightest pixel (a bright
    intruder at the illumination's maximum) below the 12-bit ceiling with room for
    noise.

    Attributes
    ----------
    f_sigma_N : float
        Photoelastic fringe force [N] per pixel-unit of S
        (:data:`photoimpact.synth.photoelastic.F_SIGMA_N`, chosen so that the
        impact's chain forces lie where a grain's G^2 rises with load).
    blur_px : float
        Gaussian sigma of the optics' blur [px]; 0.6 px: a lens slightly out of focus
        (a point spreads over about 3 x 3 px), enough to soften aliasing, small
        against a grain (~10 px).
    lit_dn : float
        Lit background above the bed [DN] (about half the 12-bit range).
    grain_dn : float
        Mean level of an unloaded grain [DN]: 19 % of the lit level, the leak of
        crossed polarisers through the disks.
    grain_spread : float
        Relative r.m.s. grain-to-grain spread of ``grain_dn`` (residual birefringence).
    gap_dn : float
        Dark gaps between grains [DN] (7 % of the lit level).
    photo_dn : float
        Photoelastic light of a fully transmitting pixel (I = 1) added to the grain
        [DN]; fringes peak slightly brighter than the lit background, as in the lab.
    intruder_dark_dn : float
        A dark (bronze, opaque) intruder [DN]: 4 % of the lit level (stray light).
    intruder_bright_dn : float
        A bright intruder [DN], 1.5 x the lit background.
    illumination_variation : float
        Half peak-to-peak variation of the multiplicative illumination field around
        its mid value (0.25: the light ranges over 0.75-1.25 across the frame, the
        kind of inhomogeneity background flattening must remove).
    offset_dn : float
        Dark offset (black level) [DN].
    electrons_per_dn : float
        Conversion gain [e-/DN]: ~16 000 e- full well over 12 bits.
    read_noise_dn : float
        Read noise r.m.s. [DN].
    noise : bool
        Add Poisson-Gaussian noise (off only for tests of the noise-free image).
    max_dn : int
        Largest count (12 bits).
    """

    f_sigma_N: float = F_SIGMA_N
    blur_px: float = 0.6
    lit_dn: float = 2000.0
    grain_dn: float = 380.0
    grain_spread: float = 0.08
    gap_dn: float = 140.0
    photo_dn: float = 2200.0
    intruder_dark_dn: float = 80.0
    intruder_bright_dn: float = 3000.0
    illumination_variation: float = 0.25
    offset_dn: float = 100.0
    electrons_per_dn: float = 4.0
    read_noise_dn: float = 2.5
    noise: bool = True
    max_dn: int = MAX_DN_12BIT

    @classmethod
    def for_scale(cls, m_per_px: float, **kwargs) -> "Optics":
        """Optics for a camera scale: the fringe force scales with the pixel size.

        Parameters
        ----------
        m_per_px : float
            Scale [m/px].
        **kwargs
            Other fields to override.
        """
        kwargs.setdefault("f_sigma_N", f_sigma_for_scale(F_SIGMA_N, m_per_px,
                                                         REFERENCE_M_PER_PX))
        return cls(**kwargs)

    def intruder_dn(self, appearance: str) -> float:
        """Level of the intruder for the scene's ``appearance`` (``dark``/``bright``)."""
        if appearance == "dark":
            return self.intruder_dark_dn
        if appearance == "bright":
            return self.intruder_bright_dn
        raise ValueError(f"appearance must be 'dark' or 'bright', got {appearance!r}")


# ---------------------------------------------------------------------------
# exact pixel coverage of polygons

@njit(cache=True)
def _line(acc, x0, y0, x1, y1, weight):
    """Accumulate the signed area of one edge into ``acc`` (font-rs accumulation).

    Pixel (i, j) is the cell [j, j + 1] x [i, i + 1]; after a cumulative sum along
    each row, ``acc`` holds the exact signed coverage of each cell by the polygon.
    ``x0``, ``x1`` must lie in [0, acc.shape[1] - 2].
    """
    if y0 == y1:
        return
    sign = weight
    if y0 > y1:
        x0, y0, x1, y1 = x1, y1, x0, y0
        sign = -weight
    h = acc.shape[0]
    ya = max(y0, 0.0)
    yb = min(y1, float(h))
    if ya >= yb:
        return
    dxdy = (x1 - x0) / (y1 - y0)
    x = x0 + (ya - y0) * dxdy
    for yi in range(int(math.floor(ya)), int(math.ceil(yb))):
        dy = min(yi + 1.0, yb) - max(float(yi), ya)
        xnext = x + dxdy * dy
        d = dy * sign
        if x < xnext:
            xa, xb = x, xnext
        else:
            xa, xb = xnext, x
        xaf = math.floor(xa)
        xai = int(xaf)
        xbc = math.ceil(xb)
        xbi = int(xbc)
        if xbi <= xai + 1:
            xmf = 0.5 * (x + xnext) - xaf
            acc[yi, xai] += d - d * xmf
            acc[yi, xai + 1] += d * xmf
        else:
            s = 1.0 / (xb - xa)
            xaf_frac = xa - xaf
            a0 = 0.5 * s * (1.0 - xaf_frac) * (1.0 - xaf_frac)
            xb_frac = xb - xbc + 1.0
            am = 0.5 * s * xb_frac * xb_frac
            acc[yi, xai] += d * a0
            if xbi == xai + 2:
                acc[yi, xai + 1] += d * (1.0 - a0 - am)
            else:
                a1 = s * (1.5 - xaf_frac)
                acc[yi, xai + 1] += d * (a1 - a0)
                for xi in range(xai + 2, xbi - 1):
                    acc[yi, xi] += d * s
                a2 = a1 + (xbi - xai - 3) * s
                acc[yi, xbi - 1] += d * (1.0 - a2 - am)
            acc[yi, xbi] += d * am
        x = xnext


@njit(cache=True)
def _clipped_line(acc, x0, y0, x1, y1, weight, width):
    """:func:`_line` for an edge split where it crosses x = 0 and x = width, each
    piece clamped into [0, width] (the winding inside the strip is unchanged)."""
    # parameters of the (at most two) crossings, in increasing order
    ta = 2.0
    tb = 2.0
    for b in (0.0, float(width)):
        if (x0 - b) * (x1 - b) < 0.0:
            t = (b - x0) / (x1 - x0)
            if t < ta:
                tb = ta
                ta = t
            else:
                tb = t
    t_prev = 0.0
    for t_next in (ta, tb, 1.0):
        if t_next > 1.0:
            continue
        xa = min(max(x0 + t_prev * (x1 - x0), 0.0), float(width))
        xb = min(max(x0 + t_next * (x1 - x0), 0.0), float(width))
        _line(acc, xa, y0 + t_prev * (y1 - y0), xb, y0 + t_next * (y1 - y0), weight)
        t_prev = t_next


@njit(cache=True)
def _accumulate_polygons(acc, polys, counts, weight, row0, col0):
    """Add closed polygons (stacked in ``polys``, ``counts`` vertices each)."""
    width = acc.shape[1] - 2
    start = 0
    for p in range(counts.size):
        n = counts[p]
        for k in range(n):
            a = start + k
            b = start + (k + 1) % n
            _clipped_line(acc, polys[a, 0] - col0 + 0.5, polys[a, 1] - row0 + 0.5,
                          polys[b, 0] - col0 + 0.5, polys[b, 1] - row0 + 0.5, weight, width)
        start += n


@njit(cache=True)
def _coverage_from_acc(acc, out):
    h, w = out.shape
    for i in range(h):
        s = 0.0
        for j in range(w):
            s += acc[i, j]
            c = abs(s)
            out[i, j] = c if c < 1.0 else 1.0


@njit(cache=True)
def _composite_acc(img, acc, row0, col0, level):
    """Composite ``level`` over ``img`` with the coverage held in accumulated form."""
    h = acc.shape[0]
    w = acc.shape[1] - 2
    for i in range(h):
        s = 0.0
        for j in range(w):
            s += acc[i, j]
            c = abs(s)
            if c > 0.0:
                if c > 1.0:
                    c = 1.0
                v = img[row0 + i, col0 + j]
                img[row0 + i, col0 + j] = v + (level - v) * c


def _stack_polygons(polygons) -> tuple[np.ndarray, np.ndarray]:
    if isinstance(polygons, np.ndarray) and polygons.ndim == 2:
        polygons = [polygons]
    polys = [np.asarray(p, dtype=np.float64).reshape(-1, 2) for p in polygons]
    polys = [p[:-1] if len(p) > 1 and np.array_equal(p[0], p[-1]) else p for p in polys]
    if not polys:
        return np.zeros((0, 2)), np.zeros(0, np.int64)
    return (np.ascontiguousarray(np.concatenate(polys)),
            np.array([len(p) for p in polys], dtype=np.int64))


def polygon_coverage(polygons, shape, origin=(0, 0)) -> np.ndarray:
    """Exact fraction of every pixel covered by polygons, averaged over the polygons.

    The area of the polygon inside each pixel square, computed exactly by signed-area
    accumulation along the edges and a running sum along rows (the scanline method
    of font rasterisers; written here because OpenCV's ``fillPoly`` gives only
    binary or approximate anti-aliased coverage). Averaging over several polygons
    (the intruder at the sub-exposure instants) gives the motion-blurred coverage.

    Parameters
    ----------
    polygons : ndarray, shape (N, 2), or sequence of them
        Closed simple polygons in pixel coordinates (u = column, r = row; pixel
        centres at integers, pixel (r, u) covers [u - 1/2, u + 1/2] x [r - 1/2, r + 1/2]).
        The last vertex need not repeat the first.
    shape : (int, int)
        Output (rows, columns).
    origin : (int, int)
        (row, column) of the output's first pixel.

    Returns
    -------
    ndarray of float64, shape ``shape``
        Coverage in [0, 1].
    """
    pts, counts = _stack_polygons(polygons)
    h, w = int(shape[0]), int(shape[1])
    out = np.zeros((h, w))
    if len(counts) == 0:
        return out
    acc = np.zeros((h, w + 2))
    _accumulate_polygons(acc, pts, counts, 1.0 / len(counts), float(origin[0]),
                         float(origin[1]))
    _coverage_from_acc(acc, out)
    return out


# ---------------------------------------------------------------------------
# illumination and camera

#: Terms of the illumination field: a broad off-centre hot spot (the light source)
#: with this width as a fraction of the frame diagonal, plus a linear tilt.
ILLUMINATION_SPOT_WIDTH = 0.55
#: Largest offset of the hot spot from the frame centre, fraction of each side.
ILLUMINATION_SPOT_OFFSET = 0.35
#: Weight of the linear tilt against the hot spot (before normalisation).
ILLUMINATION_TILT_WEIGHT = 0.6


def illumination_field(height_px: int, width_px: int, variation: float,
                       rng: np.random.Generator) -> np.ndarray:
    """A smooth, uneven, multiplicative illumination field.

    An off-centre Gaussian hot spot of width ``ILLUMINATION_SPOT_WIDTH`` times the
    frame diagonal plus a linear tilt in a random direction, rescaled so that it
    spans ``1 - variation`` to ``1 + variation`` over the frame. Its curvature is of
    order ``variation / (0.55 diagonal)^2``: smooth on the scale of a grain.

    Parameters
    ----------
    height_px, width_px : int
        Frame size.
    variation : float
        Half peak-to-peak variation around 1.
    rng : numpy.random.Generator

    Returns
    -------
    ndarray of float32, shape (height_px, width_px)
    """
    h, w = int(height_px), int(width_px)
    if variation <= 0:
        return np.ones((h, w), np.float32)
    uu = (np.arange(w) - 0.5 * (w - 1))[None, :]
    rr = (np.arange(h) - 0.5 * (h - 1))[:, None]
    diag = math.hypot(h, w)
    cu = rng.uniform(-1, 1) * ILLUMINATION_SPOT_OFFSET * w
    cr = rng.uniform(-1, 1) * ILLUMINATION_SPOT_OFFSET * h
    sig = ILLUMINATION_SPOT_WIDTH * diag
    spot = np.exp(-((uu - cu) ** 2 + (rr - cr) ** 2) / (2 * sig * sig))
    phi = rng.uniform(0, 2 * math.pi)
    tilt = (math.cos(phi) * uu + math.sin(phi) * rr) / diag
    raw = spot + ILLUMINATION_TILT_WEIGHT * tilt
    lo, hi = float(raw.min()), float(raw.max())
    field = 1.0 + variation * (2.0 * (raw - lo) / (hi - lo) - 1.0)
    return field.astype(np.float32)


#: Size of the inverse-CDF table of the camera's normal deviates (16-bit uniforms).
NORMAL_TABLE_BITS = 16


def _normal_table(bits: int = NORMAL_TABLE_BITS) -> np.ndarray:
    """Standard normal quantiles at the centres of ``2**bits`` equal-probability bins,
    rescaled to unit variance: the inverse-CDF sampler of :func:`_camera`."""
    from scipy.special import ndtri

    n = 2 ** bits
    table = ndtri((np.arange(n) + 0.5) / n)
    return (table / table.std()).astype(np.float32)


_NORMAL_TABLE = _normal_table()


@njit(cache=True)
def _camera(radiance, illum, offset, inv_e_per_dn, read_var, max_dn, raw, table, out):
    """Illumination, offset, Poisson-Gaussian noise and quantisation (in place).

    ``raw`` holds 64 random bits per 4 pixels (``None``-like empty: no noise); each
    16-bit quarter indexes ``table``, the inverse normal CDF.
    """
    rad = radiance.ravel()
    ill = illum.ravel()
    dst = out.ravel()
    m = rad.size
    noise = raw.size > 0
    off = np.float32(offset + 0.5)  # + 1/2: the cast below truncates, so this rounds
    zero = np.float32(0.0)
    top = np.float32(max_dn)
    ie = np.float32(inv_e_per_dn)
    rv = np.float32(read_var)
    word = np.uint64(0)
    for k in range(m):
        s = max(rad[k] * ill[k], zero)
        v = off + s
        if noise:
            if k % 4 == 0:
                word = raw[k // 4]
            z = table[word & np.uint64(0xFFFF)]
            word = word >> np.uint64(16)
            # shot noise (variance = signal in electrons) and read noise, in DN
            v += math.sqrt(s * ie + rv) * z
        v = min(max(v, zero), top)
        dst[k] = np.uint16(v)


# ---------------------------------------------------------------------------
# the renderer

#: Calibration chains: smallest distance between the rims of two grains of different
#: chains, in large-grain diameters (their fringes and blur must not touch).
CALIBRATION_SEPARATION_DIAMETERS = 2.0
#: Calibration grains keep this many large diameters from the frame's edges and
#: below the bed surface.
CALIBRATION_MARGIN_DIAMETERS = 1.0
#: Grains per calibration chain. A grain of a force chain in the bed is loaded
#: through contacts with *loaded* neighbours, so its light goes on across the
#: contact; an isolated loaded grain's light ends at its rim in a bright-to-dark
#: edge against unloaded neighbours, which holds a good share of its G^2 (noise-free
#: bed chains at 0.5-0.75 mm/px show 0.90-0.92 of the G^2 of their grains each
#: loaded alone). The lab calibrates in situ, G^2 against the measured local
#: pressure in the bed (Clark, Petersen & Behringer, Sec. III C), so the
#: calibration loads are carried by short straight chains of grains in contact.
CALIBRATION_CHAIN_GRAINS = 3
#: The calibration chains' walk: neighbours within ``arccos`` of this of the chain's
#: axis ...
CALIBRATION_CHAIN_MIN_COS = 0.85
#: ... chosen with weight ``exp(kappa cos)``: nearly always the straightest.
CALIBRATION_CHAIN_KAPPA = 30.0
#: Chain starts tried per chain kept, before the choice stops.
CALIBRATION_CHAIN_TRIES = 4


@dataclass(frozen=True)
class CalibrationChains:
    """Short straight force chains of the calibration frames.

    Attributes
    ----------
    grain_idx : ndarray of int
        Loaded grains (indices into the packing), chain after chain.
    load_angle_rad : ndarray
        Load axis of each grain [rad, from +u towards +r]: along the chain, as a
        bed chain's grains are loaded (:func:`photoimpact.synth.chains.walk_chain`).
    chain : ndarray of int
        Chain of each grain (0, 1, ...).
    """

    grain_idx: np.ndarray
    load_angle_rad: np.ndarray
    chain: np.ndarray

    def __len__(self) -> int:
        return len(self.grain_idx)


class Renderer:
    """Renders frames of one synthetic recording.

    Parameters
    ----------
    height_px, width_px : int
        Frame size.
    packing : Packing
        The bed's grains (:class:`photoimpact.synth.bed.Packing`), pixel coordinates.
    surface_row : float
        Image row of the bed surface [px]; above it the background is lit.
    optics : Optics
        Optical and camera constants.
    appearance : str
        ``"dark"`` or ``"bright"`` intruder.
    seed : int
        Seed of the static randomness (grain levels, illumination field).

    Attributes
    ----------
    bed : ndarray of float32
        The static scene (lit region, grains, gaps) [DN at unit illumination].
    illumination : ndarray of float32
        The multiplicative illumination field.
    """

    def __init__(self, height_px: int, width_px: int, packing, surface_row: float,
                 optics: Optics, appearance: str, seed: int):
        self.height_px = int(height_px)
        self.width_px = int(width_px)
        self.packing = packing
        self.surface_row = float(surface_row)
        self.optics = optics
        self.appearance = appearance
        self.intruder_dn = float(optics.intruder_dn(appearance))
        self.seed = int(seed)
        rng = np.random.default_rng(self.seed)
        self._centers = np.ascontiguousarray(packing.centers_px, dtype=np.float64)
        self._radii = np.ascontiguousarray(packing.radii_px, dtype=np.float64)
        self.grain_levels = (optics.grain_dn * np.clip(
            1.0 + optics.grain_spread * rng.standard_normal(len(self._radii)), 0.2, 5.0)
        ).astype(np.float32)
        self.illumination = illumination_field(self.height_px, self.width_px,
                                               optics.illumination_variation, rng)
        self.bed = self._static_bed()
        self._sprites = FringeSprites(self._centers, self._radii, optics.f_sigma_N)
        self._work = np.empty_like(self.bed)
        self._blurred = np.empty_like(self.bed)

    # ------------------------------------------------------------------ scene
    def _static_bed(self) -> np.ndarray:
        """Lit region above the surface, dark gaps below, grains as dim disks."""
        o = self.optics
        rows = np.arange(self.height_px, dtype=np.float64)
        # fraction of each pixel row [r - 1/2, r + 1/2] above the surface line
        lit = np.clip(self.surface_row - (rows - 0.5), 0.0, 1.0)
        col = (o.gap_dn + (o.lit_dn - o.gap_dn) * lit).astype(np.float32)
        bed = np.repeat(col[:, None], self.width_px, axis=1)
        if len(self._radii):
            draw_disks(bed, 0, 0, self._centers, self._radii, self.grain_levels)
        return np.ascontiguousarray(bed)

    def scene_image(self, outlines_px, grain_idx, force_N, load_angle_rad,
                    out: np.ndarray | None = None) -> np.ndarray:
        """The frame's radiance before the camera (no blur, light field or noise).

        Parameters are those of :meth:`render`.

        Returns
        -------
        ndarray of float32, shape (H, W)
            [DN at unit illumination].
        """
        img = out if out is not None else np.empty_like(self.bed)
        np.copyto(img, self.bed)
        self._sprites.draw(img, force_N, load_angle_rad, grain_idx, float(self.optics.photo_dn))
        self._draw_intruder(img, outlines_px)
        return img

    def _draw_intruder(self, img: np.ndarray, outlines_px) -> None:
        pts, counts = _stack_polygons(outlines_px)
        if len(counts) == 0:
            return
        h, w = img.shape
        r0 = max(int(math.floor(pts[:, 1].min())) - 1, 0)
        r1 = min(int(math.ceil(pts[:, 1].max())) + 2, h)
        c0 = max(int(math.floor(pts[:, 0].min())) - 1, 0)
        c1 = min(int(math.ceil(pts[:, 0].max())) + 2, w)
        if r1 <= r0 or c1 <= c0:
            return
        acc = np.zeros((r1 - r0, c1 - c0 + 2))
        _accumulate_polygons(acc, pts, counts, 1.0 / len(counts), float(r0), float(c0))
        _composite_acc(img, acc, r0, c0, self.intruder_dn)

    # ------------------------------------------------------------------ camera
    def camera(self, radiance: np.ndarray, rng: np.random.Generator,
               out: np.ndarray | None = None) -> np.ndarray:
        """Blur, illuminate, offset, add noise and quantise a radiance image.

        Poisson shot noise is drawn from its normal approximation (variance equal to
        the mean in electrons): every pixel here collects several hundred electrons
        or more, where the two agree to better than a percent, and exact Poisson
        draws would take most of the frame's time budget. The normal deviates come
        from the generator's raw bits by inverse-CDF lookup in a 2^16-entry table
        (exact in probability to 2^-16, tails cut at 4.3 sigma), three times
        faster than ``standard_normal`` for the same bits.

        Parameters
        ----------
        radiance : ndarray of float32, shape (H, W)
            [DN at unit illumination] (from :meth:`scene_image`).
        rng : numpy.random.Generator
            Source of the noise.
        out : ndarray of uint16, optional

        Returns
        -------
        ndarray of uint16
            Counts in [0, ``max_dn``].
        """
        o = self.optics
        if o.blur_px > 0:
            cv2.GaussianBlur(radiance, (0, 0), o.blur_px, dst=self._blurred,
                             borderType=cv2.BORDER_REFLECT)
            src = self._blurred
        else:
            src = radiance
        frame = out if out is not None else np.empty(radiance.shape, np.uint16)
        if o.noise:
            raw = rng.bit_generator.random_raw((src.size + 3) // 4)
        else:
            raw = np.zeros(0, np.uint64)
        _camera(np.ascontiguousarray(src), self.illumination, float(o.offset_dn),
                1.0 / float(o.electrons_per_dn), float(o.read_noise_dn) ** 2,
                float(o.max_dn), raw, _NORMAL_TABLE, frame)
        return frame

    def render(self, outlines_px, grain_idx, force_N, load_angle_rad,
               rng: np.random.Generator) -> np.ndarray:
        """One camera frame.

        Parameters
        ----------
        outlines_px : sequence of ndarray, shape (N, 2)
            Closed intruder outlines (u, r) [px] at sub-exposure instants; the
            intruder is their average (motion blur). Empty: no intruder in view.
        grain_idx : ndarray of int, shape (K,)
            Loaded grains of this frame (indices into the packing).
        force_N : ndarray, shape (K,)
            Diametral load of each [N].
        load_angle_rad : ndarray, shape (K,)
            Load axis of each, from +u towards +r [rad].
        rng : numpy.random.Generator
            Source of the camera noise.

        Returns
        -------
        ndarray of uint16, shape (H, W)
            12-bit counts. Grains hidden by the intruder are covered by it.
        """
        img = self.scene_image(outlines_px, grain_idx, force_N, load_angle_rad,
                               out=self._work)
        return self.camera(img, rng)

    # ------------------------------------------------------------------ calibration
    def calibration_chains(self, rng: np.random.Generator | None = None,
                           n_grains: int = CALIBRATION_CHAIN_GRAINS) -> CalibrationChains:
        """Short straight chains of bed grains for the calibration frames.

        Grains below the surface and away from the frame edges are taken in random
        order as chain starts, alternating small and large; from each, a chain of
        ``n_grains`` grains in contact is walked over the packing's contact graph
        along a random axis by the bed's own chain walk
        (:func:`photoimpact.synth.chains.walk_chain`, held straight by
        :data:`CALIBRATION_CHAIN_MIN_COS` and :data:`CALIBRATION_CHAIN_KAPPA`). Its
        first grain is loaded from a contact one grain further back, so both end
        grains carry the load at both of their contacts, like grains inside a longer
        chain. A chain is kept when all its grains stay within the margins and their
        rims are at least ``CALIBRATION_SEPARATION_DIAMETERS`` large diameters from
        every grain of the chains kept before.

        Parameters
        ----------
        rng : numpy.random.Generator, optional
            Order of the choice and the chains' axes; default from the renderer's
            seed.
        n_grains : int
            Grains per chain (1: isolated grains).

        Returns
        -------
        CalibrationChains
        """
        from .chains import walk_chain

        rng = rng if rng is not None else np.random.default_rng(self.seed + 1)
        c, rad = self._centers, self._radii
        empty = CalibrationChains(np.zeros(0, np.int64), np.zeros(0), np.zeros(0, np.int64))
        if len(rad) == 0:
            return empty
        d_large = 2.0 * float(rad.max())
        m = CALIBRATION_MARGIN_DIAMETERS * d_large
        ok = ((c[:, 0] - rad > m) & (c[:, 0] + rad < self.width_px - 1 - m)
              & (c[:, 1] - rad > self.surface_row + m) & (c[:, 1] + rad < self.height_px - 1 - m))
        cand = np.flatnonzero(ok)
        cand = cand[rng.permutation(len(cand))]
        split = 0.5 * (float(rad.min()) + float(rad.max()))
        small = [i for i in cand if rad[i] < split]
        large = [i for i in cand if rad[i] >= split]
        order = []
        for k in range(max(len(small), len(large))):
            if k < len(small):
                order.append(small[k])
            if k < len(large):
                order.append(large[k])
        sep = CALIBRATION_SEPARATION_DIAMETERS * d_large
        hidden = np.zeros(len(rad), bool)
        kept_g: list[int] = []
        grains, angles, chain = [], [], []
        for i in order:
            if kept_g:
                dist = np.hypot(*(c[kept_g] - c[i]).T) - rad[kept_g] - rad[i]
                if dist.min() < sep:
                    continue
            for _ in range(CALIBRATION_CHAIN_TRIES):
                phi = rng.uniform(0.0, 2.0 * math.pi)
                axis = np.array([math.cos(phi), math.sin(phi)])
                g, a = walk_chain(self.packing, int(i), axis, n_grains, hidden,
                                  CALIBRATION_CHAIN_MIN_COS, CALIBRATION_CHAIN_KAPPA,
                                  rng.random(n_grains))
                if len(g) == n_grains and np.all(ok[g]):
                    break
            else:
                continue
            if kept_g:
                dist = (np.hypot(*(c[kept_g][:, None] - c[g][None]).transpose(2, 0, 1))
                        - rad[kept_g][:, None] - rad[g][None])
                if dist.min() < sep:
                    continue
            kept_g.extend(int(v) for v in g)
            grains.append(g)
            angles.append(a)
            chain.append(np.full(len(g), len(grains) - 1, np.int64))
        if not grains:
            return empty
        return CalibrationChains(np.concatenate(grains).astype(np.int64),
                                 np.concatenate(angles), np.concatenate(chain))

    def render_calibration(self, force_per_grain_N: float, rng: np.random.Generator,
                           chains: CalibrationChains | None = None) -> np.ndarray:
        """A calibration frame: short force chains in the bed, every grain under one load.

        The chains are drawn in the bed, as in an impact frame, so that a frame
        flattened with the unloaded calibration frame (``force_per_grain_N = 0``) has
        the same background as the impact frames; no intruder.

        Parameters
        ----------
        force_per_grain_N : float
            Load carried by each grain along its chain [N] (0: the unloaded frame).
            The frame's total load (``calibration.csv``'s ``force_N``) is
            ``len(chains) * force_per_grain_N``.
        rng : numpy.random.Generator
            Source of the camera noise.
        chains : CalibrationChains, optional
            Chains to load; default :meth:`calibration_chains`.

        Returns
        -------
        ndarray of uint16, shape (H, W)
        """
        ch = self.calibration_chains() if chains is None else chains
        idx = np.asarray(ch.grain_idx, dtype=np.int64)
        angles = np.asarray(ch.load_angle_rad, dtype=np.float64)
        forces = np.full(len(idx), float(force_per_grain_N))
        if force_per_grain_N <= 0:
            idx, forces, angles = idx[:0], forces[:0], angles[:0]
        return self.render([], idx, forces, angles, rng)


# ---------------------------------------------------------------------------
# output

#: Stacks above this size [bytes] are written as BigTIFF (classic TIFF stops at 4 GiB).
BIGTIFF_THRESHOLD_BYTES = 2 ** 32 - 2 ** 25


def write_tiff_stack(path, frames: Iterable[np.ndarray], *, n_frames: int | None = None,
                     description: str | None = None) -> int:
    """Write frames as a multi-page TIFF, one uncompressed page per frame.

    The pages are written contiguously as one image series of shape (N, H, W), so
    readers can memory-map the stack (``tifffile.memmap``). The file is written to
    a temporary name in the same folder and renamed when complete: a failed run
    leaves nothing behind.

    Parameters
    ----------
    path : str or Path
        Output file.
    frames : iterable of ndarray, shape (H, W)
        Frames of one shape and dtype (uint16 here); consumed lazily.
    n_frames : int, optional
        Number of frames, when ``frames`` has no ``len``: stacks over ~4 GiB are
        written as BigTIFF (default: decided from ``len(frames)``, else classic TIFF).
    description : str, optional
        ImageDescription of the first page (7-bit ASCII).

    Returns
    -------
    int
        Number of frames written.

    Raises
    ------
    ValueError
        When a frame is not 2-D or differs in shape or dtype from the first.
    """
    import tifffile

    path = Path(path)
    if n_frames is None and hasattr(frames, "__len__"):
        n_frames = len(frames)
    it = iter(frames)
    fd, tmp = tempfile.mkstemp(prefix=path.name + ".", suffix=".tmp", dir=path.parent)
    os.close(fd)
    count = 0
    try:
        first = next(it, None)
        if first is None:
            raise ValueError("no frames to write")
        first = np.ascontiguousarray(first)
        if first.ndim != 2:
            raise ValueError(f"frames must be 2-D, got shape {first.shape}")
        big = n_frames is not None and n_frames * first.nbytes > BIGTIFF_THRESHOLD_BYTES
        with tifffile.TiffWriter(tmp, bigtiff=big) as tif:
            frame = first
            while frame is not None:
                frame = np.ascontiguousarray(frame)
                if frame.shape != first.shape or frame.dtype != first.dtype:
                    raise ValueError(f"frame {count} has shape {frame.shape} {frame.dtype}, "
                                     f"expected {first.shape} {first.dtype}")
                tif.write(frame, contiguous=True, photometric="minisblack",
                          description=description if count == 0 else None)
                count += 1
                frame = next(it, None)
        os.replace(tmp, path)
    except BaseException:
        try:
            os.unlink(tmp)
        except OSError:
            pass
        raise
    return count

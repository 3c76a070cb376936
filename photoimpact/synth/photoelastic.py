"""Photoelastic response of a disk under diametral load, as a camera sees it.

A grain of a force chain carries a load ``F`` pushed in at two opposite points of
its rim (a *diametral* load, along the chain). Between crossed circular polarisers
(a dark-field circular polariscope) it shows the isochromatic fringes

    I(x, y) = sin^2(pi N),     N = (sigma_1 - sigma_2) t / f_sigma,

where ``sigma_1 - sigma_2`` is the principal stress difference, ``t`` the disk
thickness and ``f_sigma`` the material's stress fringe value [N/m]. For the disk
the stress is proportional to ``F / t`` and the fringe order is

    N = F S(x, y) / F_sigma,

with the **normalised stress difference** ``S = (sigma_1 - sigma_2) t / F``
(:func:`stress_difference`). ``S`` has the units of 1/length and scales as ``1/R``:
``S(x, y; R) = s(x/R, y/R) / R``. In this package lengths are pixels, so ``S`` is
per pixel and the *fringe force* ``F_sigma = f_sigma * m_per_px`` [N] is the force
that gives one fringe order per unit of ``S`` measured per pixel (see
:data:`F_SIGMA_N`).

The closed form of ``S`` (Frocht, *Photoelasticity*, vol. II, 1948; Timoshenko &
Goodier, *Theory of Elasticity*, the disk in diametral compression) is the superposition of two Flamant
(Boussinesq) point-load solutions, one from each loaded point, and a uniform
isotropic tension ``F / (pi t R)``. The isotropic part does not change
``sigma_1 - sigma_2``, and each Flamant stress is purely radial from its load
point, ``sigma_r = -(2 F / (pi t)) cos(theta) / r``, so the stress is
``alpha e_A e_A^T + beta e_B e_B^T`` with ``alpha = (2F/(pi t)) cos(theta_A)/r_A``
(and B alike), whose principal difference is

    sigma_1 - sigma_2 = sqrt((alpha + beta)^2 - 4 alpha beta sin^2(gamma)),

``gamma`` the angle between the two rays ``e_A``, ``e_B``. At the centre this is
the textbook ``8 F / (pi t D)``.

**Pixel integration.** A sensor pixel integrates the light over its area; when
fringes are finer than a pixel they average out to 1/2 and the image gradient, and
with it G^2, stops growing with the load (saturation). Point sampling would
instead alias the fine fringes into spurious coarse ones. The pixel average of
``sin^2(psi) = (1 - cos(2 psi)) / 2`` is computed analytically for a phase that is
linear across the pixel: the mean of ``cos(phi0 + gx x + gy y)`` over the unit
square is ``cos(phi0) sinc(gx / 2) sinc(gy / 2)`` (``sinc(x) = sin(x) / x``), with
``gx``, ``gy`` the phase differences across the pixel (secants between the
mid-points of opposite pixel edges). Near the load points, where the phase is
far from linear, the fringes are so fine that both this and the exact average
are 1/2; :func:`pixel_average_intensity` is compared against brute-force
supersampling in the tests.

**G^2.** :func:`g2_image` is the photoelastic labs' gradient-squared stencil: four
central differences across the pixel (horizontal, vertical, both diagonals),
squared and weighted 1/4, 1/4, 1/8, 1/8. :func:`grain_g2_curve` gives the per-grain
summed G^2 of one rendered grain against its load. At ~10 px per grain the fringes
are not resolved, and the per-grain G^2 grows about as ``F^2`` (not linearly) up to
about one fringe force, then saturates (:data:`F_SIGMA_N`): a calibration must
use the curve, not one factor, over a wide range of loads.

**Speed.** A chain keeps its grains and load axes over many frames, so the
renderer draws chain grains from cached unit-force sprites (:class:`FringeSprites`);
grains under several loads at once are computed directly with their stresses
superposed.
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit

from ..stages.g2 import G2_WEIGHTS, g2_image  # the one implementation of the labs' stencil

#: Scale at which :data:`F_SIGMA_N` is stated [m/px]: the paper's camera, 256 x 584 px
#: with about 10 px per grain diameter (Clark, Petersen & Behringer, Sec. III A).
REFERENCE_M_PER_PX = 5.0e-4

#: Fringe force [N] of the synthetic grains at :data:`REFERENCE_M_PER_PX`: one fringe
#: order per unit of ``F S`` with ``S`` per pixel, i.e. a stress fringe value
#: ``f_sigma = F_SIGMA_N / REFERENCE_M_PER_PX = 8 kN/m`` for the 3 mm disks, a hard
#: material (a grain under 5 N shows less than one fringe order at its centre).
#:
#: Chosen, as the lab chose its hard photoelastic material, so that the impact's
#: chain forces (0.05-5 N per chain: ``B0 v^2 cos^2(phi) ~ 76 N/m`` at
#: ``v^2 = 10 m^2/s^2`` over a ~0.1 m nose side, shared by a few simultaneous
#: chains; up to ~5 N at 6 m/s) fall where a grain's summed G^2 still rises with the
#: load. At ~10 px per grain the fringes are not resolved: near a load point
#: ``N ~ (2 F / (pi F_sigma)) / r_px``, and once fringes finer than a pixel (and the
#: optics' blur) cover the grain out to its rim, the pixel average tends to 1/2 and
#: G^2 stops growing. :func:`grain_g2_curve` measures (optics of
#: :class:`~photoimpact.synth.render.Optics`, 16 poses): the per-grain G^2 above the
#: unloaded grain grows as ``F^2.0-2.8`` for ``F / F_sigma`` up to ~1 (log-slope
#: still >= 1 up to 1.29 F_sigma for 4.3 mm grains and 1.61 F_sigma for 6 mm), peaks
#: at 1.73 F_sigma (4.3 mm) and 4.5 F_sigma (6 mm; flat above ~2 F_sigma), then
#: falls to ~0.6 of its peak, the fully saturated grain. With 4 N: rising over
#: 0.05-5 N for both sizes, saturated above ~7-8 N.
F_SIGMA_N = 4.0

#: Radius [px] of the core within which the point-load singularity is softened
#: (``1/r^2 -> 1/(r^2 + r_c^2)``). Without it a sample point that falls next to a
#: load point gives its pixel a spurious half-saturated value at tiny loads. The core
#: is a fraction of a pixel, so it changes only the pixel that holds the load point,
#: which is saturated anyway above ~1 N; it plays the part of the contact's finite
#: width.
CONTACT_CORE_PX = 0.3


def f_sigma_for_scale(f_sigma_N: float, m_per_px: float,
                      reference_m_per_px: float = REFERENCE_M_PER_PX) -> float:
    """Fringe force of the same material at another camera scale.

    ``S`` is per pixel, so ``F_sigma = f_sigma * m_per_px`` scales with the pixel size.

    Parameters
    ----------
    f_sigma_N : float
        Fringe force [N] at ``reference_m_per_px``.
    m_per_px : float
        Camera scale [m/px].
    reference_m_per_px : float
        Scale at which ``f_sigma_N`` is stated [m/px].

    Returns
    -------
    float
        Fringe force [N] at ``m_per_px``.
    """
    return f_sigma_N * m_per_px / reference_m_per_px


# ---------------------------------------------------------------------------
# the stress field

_CORE2 = CONTACT_CORE_PX * CONTACT_CORE_PX
#: Smallest r^2 in the exact field (avoids 0/0 exactly at a load point).
_TINY2 = 1e-24

@njit(cache=True)
def _s_point(x, y, cu, cr, radius, ca, sa, core2):
    """S at (x, y) for a disk centred (cu, cr), load axis (ca, sa), core radius^2 core2."""
    # load points A = c - R e and B = c + R e; the loads push inward (A along +e, B along -e)
    ax = x - (cu - radius * ca)
    ay = y - (cr - radius * sa)
    bx = x - (cu + radius * ca)
    by = y - (cr + radius * sa)
    ra2 = ax * ax + ay * ay + core2
    rb2 = bx * bx + by * by + core2
    # cos(theta) / r of each Flamant solution: projection on the inward load direction / r^2
    a = (ax * ca + ay * sa) / ra2
    b = -(bx * ca + by * sa) / rb2
    cross = ax * by - ay * bx
    sin2 = cross * cross / (ra2 * rb2)
    d2 = (a + b) * (a + b) - 4.0 * a * b * sin2
    return (2.0 / math.pi) * math.sqrt(max(d2, 0.0))


@njit(cache=True)
def _s_field(x, y, cu, cr, radius, ca, sa, core2, out):
    for i in range(x.size):
        out[i] = _s_point(x[i], y[i], cu, cr, radius, ca, sa, core2)


def stress_difference(x, y, radius: float, load_angle_rad: float = 0.0,
                      center=(0.0, 0.0), core_px: float = 0.0) -> np.ndarray:
    """Normalised principal stress difference of a disk under a diametral load.

    Parameters
    ----------
    x, y : array_like
        Points (any common shape), in the same length unit as ``radius`` (pixels
        here: ``x`` = column u, ``y`` = row r).
    radius : float
        Disk radius R.
    load_angle_rad : float
        Direction of the load axis, measured from +x towards +y.
    center : (float, float)
        Disk centre.
    core_px : float
        Radius of the softened core around each load point (0: the exact field;
        the renderer uses :data:`CONTACT_CORE_PX`).

    Returns
    -------
    ndarray
        ``S = (sigma_1 - sigma_2) t / F`` [1/length unit]: the fringe order is
        ``F S / F_sigma``. ``S = 4 / (pi R)`` at the centre and ``S -> inf`` at the
        two load points. Values outside the disk are the formula's continuation and
        have no meaning.
    """
    x = np.asarray(x, dtype=np.float64)
    y = np.asarray(y, dtype=np.float64)
    x, y = np.broadcast_arrays(x, y)
    out = np.empty(x.size, dtype=np.float64)
    _s_field(np.ascontiguousarray(x).ravel(), np.ascontiguousarray(y).ravel(),
             float(center[0]), float(center[1]), float(radius), math.cos(load_angle_rad),
             math.sin(load_angle_rad), max(core_px * core_px, _TINY2), out)
    return out.reshape(x.shape)


def fringe_intensity(force_N, s, f_sigma_N: float = F_SIGMA_N) -> np.ndarray:
    """Dark-field intensity ``sin^2(pi F S / F_sigma)`` at points (no pixel averaging).

    Parameters
    ----------
    force_N : float or array_like
        Diametral load F [N].
    s : array_like
        Normalised stress difference S (:func:`stress_difference`) [1/px].
    f_sigma_N : float
        Fringe force [N].

    Returns
    -------
    ndarray
        Intensity in [0, 1] relative to the fully transmitting state.
    """
    return np.sin(np.pi * np.asarray(force_N) * np.asarray(s) / f_sigma_N) ** 2


# ---------------------------------------------------------------------------
# pixels

@njit(cache=True)
def _sinc(x):
    if abs(x) < 1e-4:
        return 1.0 - x * x / 6.0
    return math.sin(x) / x


@njit(cache=True)
def _disk_box(cu, cr, rad, row0, col0, h, w):
    """Rows ``[i0, i1)`` and columns ``[j0, j1)`` of an ``h x w`` window (top-left pixel
    ``(row0, col0)`` of the frame) that a disk of radius ``rad`` at ``(cu, cr)`` can cover,
    :func:`disk_coverage`'s half-pixel rim included."""
    i0 = max(int(math.floor(cr - rad - 0.5)) - row0, 0)
    i1 = min(int(math.ceil(cr + rad + 0.5)) - row0 + 1, h)
    j0 = max(int(math.floor(cu - rad - 0.5)) - col0, 0)
    j1 = min(int(math.ceil(cu + rad + 0.5)) - col0 + 1, w)
    return i0, i1, j0, j1


@njit(cache=True)
def disk_coverage(du, dr, radius):
    """Fraction of the pixel at offset (du, dr) from a disk's centre covered by the disk.

    Signed-distance anti-aliasing, ``clip(R - d + 1/2, 0, 1)``: the exact coverage of
    a straight edge crossing the pixel parallel to a side, within a few % for a
    ~5 px disk.
    """
    d = math.sqrt(du * du + dr * dr)
    c = radius - d + 0.5
    if c <= 0.0:
        return 0.0
    if c >= 1.0:
        return 1.0
    return c


@njit(cache=True)
def _phase(x, y, cu, cr, radius, lf, lc, ls, k0, k1, coef, core2):
    """Fringe phase ``pi N`` at (x, y) of a disk under the loads ``k0:k1``.

    The stresses of several diametral loads on one grain superpose (linear
    elasticity): each is ``F (a e_A e_A^T + b e_B e_B^T)`` up to a common factor and
    an isotropic part (which drops out of ``sigma_1 - sigma_2``), and the principal
    difference of the sum is ``sqrt((s_xx - s_yy)^2 + 4 s_xy^2)``. For one load this
    is ``F S`` of :func:`_s_point`. ``coef = 2 / F_sigma`` (``pi * (2 / pi) / F_sigma``).
    """
    dxy = 0.0
    sxy = 0.0
    for k in range(k0, k1):
        ca = lc[k]
        sa = ls[k]
        ax = x - (cu - radius * ca)
        ay = y - (cr - radius * sa)
        bx = x - (cu + radius * ca)
        by = y - (cr + radius * sa)
        ra2 = ax * ax + ay * ay + _TINY2
        rb2 = bx * bx + by * by + _TINY2
        # load * cos(theta) / r of each Flamant solution (1/r softened within the
        # core), divided by r^2 to normalise the ray vectors below
        fa = lf[k] * (ax * ca + ay * sa) / ((ra2 + core2) * ra2)
        fb = -lf[k] * (bx * ca + by * sa) / ((rb2 + core2) * rb2)
        dxy += fa * (ax * ax - ay * ay) + fb * (bx * bx - by * by)
        sxy += fa * ax * ay + fb * bx * by
    return coef * math.sqrt(dxy * dxy + 4.0 * sxy * sxy)


@njit(cache=True)
def _pixel_fringe(u, r, cu, cr, radius, lf, lc, ls, k0, k1, coef):
    """Pixel-averaged ``sin^2(phase)`` over the unit pixel centred (u, r)."""
    p0 = _phase(u, r, cu, cr, radius, lf, lc, ls, k0, k1, coef, _CORE2)
    pl = _phase(u - 0.5, r, cu, cr, radius, lf, lc, ls, k0, k1, coef, _CORE2)
    pr = _phase(u + 0.5, r, cu, cr, radius, lf, lc, ls, k0, k1, coef, _CORE2)
    pu = _phase(u, r - 0.5, cu, cr, radius, lf, lc, ls, k0, k1, coef, _CORE2)
    pd = _phase(u, r + 0.5, cu, cr, radius, lf, lc, ls, k0, k1, coef, _CORE2)
    # mean of cos(2 phase) for a phase linear across the pixel (module docstring)
    mean_cos = math.cos(2.0 * p0) * _sinc(pr - pl) * _sinc(pd - pu)
    return 0.5 * (1.0 - mean_cos)


@njit(cache=True)
def _add_sorted_loads(img, row0, col0, centers, radii, grain, lf, lc, ls, coef, amplitude):
    h, w = img.shape
    n = grain.size
    k0 = 0
    while k0 < n:
        g = grain[k0]
        k1 = k0 + 1
        while k1 < n and grain[k1] == g:
            k1 += 1
        cu = centers[g, 0]
        cr = centers[g, 1]
        rad = radii[g]
        i0, i1, j0, j1 = _disk_box(cu, cr, rad, row0, col0, h, w)
        for i in range(i0, i1):
            r = float(i + row0)
            for j in range(j0, j1):
                u = float(j + col0)
                cov = disk_coverage(u - cu, r - cr, rad)
                if cov == 0.0:
                    continue
                img[i, j] += amplitude * cov * _pixel_fringe(u, r, cu, cr, rad, lf, lc, ls,
                                                             k0, k1, coef)
        k0 = k1


def _checked_loads(n_grains, forces, angles, idx):
    """Loads as flat arrays, those with a positive force only; bad input raises."""
    idx = np.asarray(idx, dtype=np.int64).reshape(-1)
    forces = np.asarray(forces, dtype=np.float64).reshape(-1)
    angles = np.asarray(angles, dtype=np.float64).reshape(-1)
    if not (idx.size == forces.size == angles.size):
        raise ValueError("grain indices, forces and load angles must have the same length, "
                         f"got {idx.size}, {forces.size}, {angles.size}")
    if idx.size and (idx.min() < 0 or idx.max() >= n_grains):
        raise ValueError(f"grain index out of range 0..{n_grains - 1}")
    if not (np.all(np.isfinite(forces)) and np.all(np.isfinite(angles))):
        raise ValueError("loads must be finite")
    keep = forces > 0
    if not keep.all():
        idx, forces, angles = idx[keep], forces[keep], angles[keep]
    return idx, forces, angles


def add_loaded_grains(img, row0, col0, centers, radii, forces, angles, idx, f_sigma,
                      amplitude) -> None:
    """Add the photoelastic light of loaded grains to an image (in place).

    A grain listed several times (on several chains) is drawn once, under the
    superposed stress of all its loads.

    Parameters
    ----------
    img : ndarray of float32, shape (H, W)
        Image; ``img[i, j]`` is the pixel at row ``row0 + i``, column ``col0 + j``.
    row0, col0 : int
        Position of ``img``'s first pixel in frame coordinates.
    centers : ndarray of float64, shape (N, 2)
        Grain centres (u, r) [px].
    radii : ndarray of float64, shape (N,)
        Grain radii [px].
    forces, angles : ndarray, shape (K,)
        Load [N] and load-axis angle [rad, from +u towards +r] of each load.
    idx : ndarray of int, shape (K,)
        Grain carrying each load.
    f_sigma : float
        Fringe force [N].
    amplitude : float
        Light of a fully transmitting pixel (I = 1), in the image's units.

    Raises
    ------
    ValueError
        For loads of different lengths, a grain index out of range or a load that
        is not finite.
    """
    centers = np.ascontiguousarray(centers, dtype=np.float64).reshape(-1, 2)
    radii = np.ascontiguousarray(radii, dtype=np.float64).reshape(-1)
    idx, forces, angles = _checked_loads(len(radii), forces, angles, idx)
    if idx.size == 0:
        return
    order = np.argsort(idx, kind="stable")
    _add_sorted_loads(img, int(row0), int(col0), centers, radii, idx[order], forces[order],
                      np.cos(angles[order]), np.sin(angles[order]), 2.0 / float(f_sigma),
                      float(amplitude))


#: Load axes are quantised to this many steps over pi for the sprite cache
#: (0.18 deg: far below what a 10 px grain shows).
SPRITE_ANGLE_STEPS = 1024
#: Sprites kept by :class:`FringeSprites` before it starts afresh (4 kB each).
SPRITE_CACHE_SLOTS = 4096


@njit(cache=True)
def _build_sprites(slots, grains, cos_a, sin_a, centers, radii, coef, p1, dx, dy, cov,
                   origin):
    """Unit-force fringe phase, its secants across each pixel, and disk coverage."""
    size = p1.shape[1]
    lf = np.ones(1)
    lc = np.empty(1)
    ls = np.empty(1)
    for k in range(slots.size):
        sl = slots[k]
        g = grains[k]
        cu = centers[g, 0]
        cr = centers[g, 1]
        rad = radii[g]
        lc[0] = cos_a[k]
        ls[0] = sin_a[k]
        r0 = int(math.floor(cr - rad - 0.5))
        c0 = int(math.floor(cu - rad - 0.5))
        origin[sl, 0] = r0
        origin[sl, 1] = c0
        for i in range(size):
            r = float(r0 + i)
            for j in range(size):
                u = float(c0 + j)
                c = disk_coverage(u - cu, r - cr, rad)
                cov[sl, i, j] = c
                if c == 0.0:
                    continue
                p1[sl, i, j] = _phase(u, r, cu, cr, rad, lf, lc, ls, 0, 1, coef, _CORE2)
                dx[sl, i, j] = (_phase(u + 0.5, r, cu, cr, rad, lf, lc, ls, 0, 1, coef, _CORE2)
                                - _phase(u - 0.5, r, cu, cr, rad, lf, lc, ls, 0, 1, coef,
                                         _CORE2))
                dy[sl, i, j] = (_phase(u, r + 0.5, cu, cr, rad, lf, lc, ls, 0, 1, coef, _CORE2)
                                - _phase(u, r - 0.5, cu, cr, rad, lf, lc, ls, 0, 1, coef,
                                         _CORE2))


@njit(cache=True)
def _draw_sprites(img, row0, col0, slots, forces, p1, dx, dy, cov, origin, amplitude):
    """Add ``amplitude * cov * <sin^2(F phase_1)>`` of cached sprites to ``img``.

    A single load's phase is proportional to its force, so the pixel average of
    :func:`_pixel_fringe` is ``1/2 (1 - cos(2 F p1) sinc(F dx) sinc(F dy))``.
    """
    h, w = img.shape
    size = p1.shape[1]
    for k in range(slots.size):
        sl = slots[k]
        f = forces[k]
        i_off = origin[sl, 0] - row0
        j_off = origin[sl, 1] - col0
        for i in range(size):
            ii = i + i_off
            if ii < 0 or ii >= h:
                continue
            for j in range(size):
                jj = j + j_off
                if jj < 0 or jj >= w:
                    continue
                c = cov[sl, i, j]
                if c == 0.0:
                    continue
                mean_cos = (math.cos(2.0 * f * p1[sl, i, j]) * _sinc(f * dx[sl, i, j])
                            * _sinc(f * dy[sl, i, j]))
                img[ii, jj] += amplitude * c * 0.5 * (1.0 - mean_cos)


class FringeSprites:
    """Loaded grains drawn from cached unit-force sprites (the renderer's fast path).

    A chain keeps its grains and their load axes while its force rises and falls
    over many frames, so the geometry of each (grain, load axis) pair - the
    unit-force phase, its secants across every pixel and the disk coverage - is
    computed once and each frame only evaluates the pixel average for its force.
    Grains under several loads at once (on two chains) are computed directly
    (:func:`add_loaded_grains`), their stresses superposed. The drawn image is the
    same as :func:`add_loaded_grains` up to the quantised load axis
    (:data:`SPRITE_ANGLE_STEPS`).

    Parameters
    ----------
    centers : ndarray, shape (N, 2)
        Grain centres (u, r) [px].
    radii : ndarray, shape (N,)
        Grain radii [px].
    f_sigma : float
        Fringe force [N].
    slots : int
        Cache capacity (sprites); the cache starts afresh when full.
    """

    def __init__(self, centers, radii, f_sigma: float, slots: int = SPRITE_CACHE_SLOTS):
        self.centers = np.ascontiguousarray(centers, dtype=np.float64).reshape(-1, 2)
        self.radii = np.ascontiguousarray(radii, dtype=np.float64).reshape(-1)
        self.f_sigma = float(f_sigma)
        self.coef = 2.0 / self.f_sigma
        rmax = float(self.radii.max()) if self.radii.size else 1.0
        size = 2 * int(math.ceil(rmax)) + 4
        self.slots = int(slots)
        self.p1 = np.zeros((self.slots, size, size), np.float32)
        self.dx = np.zeros_like(self.p1)
        self.dy = np.zeros_like(self.p1)
        self.cov = np.zeros_like(self.p1)
        self.origin = np.zeros((self.slots, 2), np.int64)
        self._slot: dict[tuple[int, int], int] = {}

    def _slots_for(self, grains: np.ndarray, steps: np.ndarray) -> np.ndarray:
        if len(self._slot) + len(grains) > self.slots:
            self._slot.clear()
        out = np.empty(len(grains), np.int64)
        new_k = []
        table = self._slot
        for k, key in enumerate(zip(grains.tolist(), steps.tolist())):
            sl = table.get(key)
            if sl is None:
                sl = len(table)
                table[key] = sl
                new_k.append(k)
            out[k] = sl
        if new_k:
            new_k = np.array(new_k)
            ang = steps[new_k] * (math.pi / SPRITE_ANGLE_STEPS)
            _build_sprites(out[new_k], grains[new_k], np.cos(ang), np.sin(ang), self.centers,
                           self.radii, self.coef, self.p1, self.dx, self.dy, self.cov,
                           self.origin)
        return out

    def draw(self, img, forces, angles, idx, amplitude, row0: int = 0, col0: int = 0) -> None:
        """Add the light of loaded grains to ``img`` (as :func:`add_loaded_grains`).

        Parameters
        ----------
        img : ndarray of float32, shape (H, W)
        forces, angles, idx : ndarray, shape (K,)
            Load [N], load axis [rad] and grain of each load.
        amplitude : float
            Light of a fully transmitting pixel.
        row0, col0 : int
            Frame position of ``img``'s first pixel.
        """
        idx, forces, angles = _checked_loads(len(self.radii), forces, angles, idx)
        if idx.size == 0:
            return
        counts = np.bincount(idx, minlength=len(self.radii))
        multi = counts[idx] > 1
        if multi.any():
            add_loaded_grains(img, row0, col0, self.centers, self.radii, forces[multi],
                              angles[multi], idx[multi], self.f_sigma, amplitude)
            single = ~multi
            idx, forces, angles = idx[single], forces[single], angles[single]
        if idx.size == 0:
            return
        if idx.size > self.slots:  # more loads than the cache holds: compute them directly
            add_loaded_grains(img, row0, col0, self.centers, self.radii, forces, angles, idx,
                              self.f_sigma, amplitude)
            return
        steps = np.round(np.mod(angles, math.pi) * (SPRITE_ANGLE_STEPS / math.pi)
                         ).astype(np.int64) % SPRITE_ANGLE_STEPS
        slots = self._slots_for(idx, steps)
        _draw_sprites(img, int(row0), int(col0), slots, forces, self.p1, self.dx, self.dy,
                      self.cov, self.origin, float(amplitude))


@njit(cache=True)
def draw_disks(img, row0, col0, centers, radii, levels):
    """Paint anti-aliased disks of uniform level over an image (in place).

    Where disks overlap (bed grains may overlap by a few % of a radius) the pixel
    takes the disk of largest coverage: ``img = img (1 - c) + level c``.
    """
    h, w = img.shape
    n = radii.size
    cover = np.zeros((h, w), np.float32)
    level = np.zeros((h, w), np.float32)
    for g in range(n):
        cu = centers[g, 0]
        cr = centers[g, 1]
        rad = radii[g]
        i0, i1, j0, j1 = _disk_box(cu, cr, rad, row0, col0, h, w)
        for i in range(i0, i1):
            for j in range(j0, j1):
                c = disk_coverage(j + col0 - cu, i + row0 - cr, rad)
                if c > cover[i, j]:
                    cover[i, j] = c
                    level[i, j] = levels[g]
    for i in range(h):
        for j in range(w):
            c = cover[i, j]
            if c > 0.0:
                img[i, j] = img[i, j] * (1.0 - c) + level[i, j] * c


def pixel_average_intensity(radius_px: float, force_N: float, load_angle_rad: float = 0.0,
                            center=(0.0, 0.0), f_sigma_N: float = F_SIGMA_N,
                            shape=None, origin=None) -> np.ndarray:
    """Pixel-averaged fringe intensity of one loaded disk, times its pixel coverage.

    Parameters
    ----------
    radius_px : float
        Disk radius [px].
    force_N : float
        Diametral load [N].
    load_angle_rad : float
        Load axis from +u towards +r.
    center : (float, float)
        Disk centre (u, r) [px].
    f_sigma_N : float
        Fringe force [N].
    shape : (int, int), optional
        Output shape; default just covers the disk.
    origin : (int, int), optional
        (row, column) of the output's first pixel; default such that the disk is
        centred.

    Returns
    -------
    ndarray of float32
        Intensity in [0, 1] per pixel.
    """
    if shape is None:
        side = 2 * int(math.ceil(radius_px)) + 3
        shape = (side, side)
    if origin is None:
        origin = (int(round(center[1])) - shape[0] // 2, int(round(center[0])) - shape[1] // 2)
    img = np.zeros(shape, np.float32)
    add_loaded_grains(img, int(origin[0]), int(origin[1]),
                      np.array([center], dtype=np.float64), np.array([radius_px], float),
                      np.array([force_N], float), np.array([load_angle_rad], float),
                      np.array([0], np.int64), float(f_sigma_N), 1.0)
    return img


#: Number of (load angle, sub-pixel offset) poses over which ``grain_g2_curve`` averages.
G2_CURVE_POSES = 16


def grain_g2_curve(optics, radius_px: float, forces_N, *, patch_px: int | None = None,
                   poses: int = G2_CURVE_POSES, subtract_unloaded: bool = False) -> np.ndarray:
    """Per-grain summed G^2 of one rendered grain against its diametral load.

    The grain is drawn as the renderer draws a bed grain (dim disk on the dark gap
    level, plus the pixel-averaged photoelastic light), blurred by the optics, without
    noise and with uniform illumination, in *flattened units* (the image divided by
    the illumination and the lit background level ``optics.lit_dn``). G^2
    (:func:`g2_image`) is summed over a square patch around the grain and averaged
    over ``poses`` load angles and sub-pixel positions (fixed, evenly spread).

    The grain is isolated on the gap level. A grain inside the bed, whose load
    points touch its neighbours, shows less G^2 at small loads (its rim has less
    contrast there): about 0.4-0.7 of this curve below 1 N and 0.85-0.92 above
    2 N with the default optics. The calibration frames of
    :meth:`~photoimpact.synth.render.Renderer.render_calibration` load grains inside
    the bed for that reason, in short chains of grains in contact
    (:data:`~photoimpact.synth.render.CALIBRATION_CHAIN_GRAINS`).

    Parameters
    ----------
    optics : Optics
        Levels, blur and fringe force (:class:`photoimpact.synth.render.Optics`).
    radius_px : float
        Grain radius [px].
    forces_N : array_like
        Loads [N].
    patch_px : int, optional
        Side of the summing patch [px]; default ``2 ceil(R) + 7`` (the grain and its
        blur).
    poses : int
        Number of poses averaged.
    subtract_unloaded : bool
        Subtract the G^2 of the unloaded grain (its dim rim).

    Returns
    -------
    ndarray of float64
        Summed G^2 per grain [(lit level)^2], one value per load.
    """
    import cv2

    forces = np.atleast_1d(np.asarray(forces_N, dtype=np.float64))
    side = patch_px if patch_px is not None else 2 * int(math.ceil(radius_px)) + 7
    pad = 4  # blur support and the stencil's border, outside the patch
    full = side + 2 * pad
    lit = float(optics.lit_dn)
    gap, grain, amp = optics.gap_dn / lit, optics.grain_dn / lit, optics.photo_dn / lit
    out = np.zeros(len(forces))
    centre = 0.5 * (full - 1)
    for p in range(poses):
        angle = math.pi * (p + 0.5) / poses
        # low-discrepancy sub-pixel offsets (golden-ratio sequence)
        off_u = ((p * 0.6180339887) % 1.0) - 0.5
        off_r = ((p * 0.7548776662 + 0.5) % 1.0) - 0.5
        cen = np.array([[centre + off_u, centre + off_r]])
        base = np.full((full, full), gap, np.float32)
        draw_disks(base, 0, 0, cen, np.array([radius_px], float), np.array([grain], np.float32))
        for k, f in enumerate(forces):
            img = base.copy()
            if f > 0:
                add_loaded_grains(img, 0, 0, cen, np.array([radius_px], float),
                                  np.array([f]), np.array([angle]), np.array([0], np.int64),
                                  float(optics.f_sigma_N), float(amp))
            if optics.blur_px > 0:
                img = cv2.GaussianBlur(img, (0, 0), optics.blur_px,
                                       borderType=cv2.BORDER_REPLICATE)
            g2 = g2_image(img)[pad - 1:pad - 1 + side, pad - 1:pad - 1 + side]
            out[k] += g2.sum()
        if subtract_unloaded:
            img = base
            if optics.blur_px > 0:
                img = cv2.GaussianBlur(base, (0, 0), optics.blur_px,
                                       borderType=cv2.BORDER_REPLICATE)
            out -= g2_image(img)[pad - 1:pad - 1 + side, pad - 1:pad - 1 + side].sum()
    return out / poses

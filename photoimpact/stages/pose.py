"""Stage 3: pose of the intruder in every frame, the impact instant and the stop.

The pose is the centre of mass ``(u, r)`` [px] of the scene's outline (not of the
dark or bright pixels) and the tilt ``theta`` [rad] (SPEC.md sign). It is found by
fitting the known outline (:class:`~photoimpact.geometry.IntruderGeometry`) to the
intensity edges of the frame:

1. **Outline probes.** About ``DEFAULT_N_PROBES`` points at equal arc length along
   the outline, leaving out corners and the rounded tip, where the edge has no
   single normal. Each carries its outward normal.
2. **Edge profiles.** For a trial pose, the frame is sampled (bilinear) along each
   probe's normal at whole-pixel offsets ``-K..K`` (``K = 3``). The two innermost
   samples give the intruder's level ``a``, the two outermost the local outside
   level ``b``; both are local, so a smooth uneven illumination cancels. The
   sub-pixel edge offset is the *area* estimate ``e = 1.5 - sum_j (p_j - a) /
   (b - a)`` over the three central samples: for a straight edge it is exactly the
   position where the (anti-aliased, optically or motion blurred) profile is half
   way between the two levels, i.e. the 50 % point, and, unlike a threshold
   crossing, it has no bias that depends on where the edge falls between two pixel
   centres. The 50 % crossing of the same profile is also located; a probe whose two
   estimates disagree, whose contrast has the wrong sign for the scene's
   ``appearance`` or is below ``MIN_CONTRAST_SIGMAS`` times the image noise (a dark
   gap between grains next to a dark intruder, a bright loaded grain next to a
   bright one), is dropped, and so is the estimate of a probe whose profile
   straddles the bed surface line (which the optics blur into the edge).
3. **Against the unloaded scene.** In the bed, grains and gaps just outside the
   edge make ``b`` a poor guess of what lies right at the edge. A static scene
   ``B`` models the profile instead: ``p_j = a + (B_j - a) o(j - e)``, ``o`` a
   blurred-step template of width ``sigma``, plus the scene's slope along the
   profile to first order: a scene ``R`` that varies within the blur adds
   ``sigma^2 B'_j o'(j - e)`` (for a linear ``R`` exactly, since ``int G(j - y)
   (y - j) dy`` over the visible side is ``sigma^2 G(j - e)``), and inside the
   edge ``B`` is extrapolated from the first sample beyond. Without that term a
   grain's rim or a gap right beyond the edge biased it, and, under a flat surface
   the packing is layered, so a flat bottom's depth erred by +-0.02-0.04 px with
   every grain layer it passed. One Gauss-Newton step gives ``e``, weighted by
   ``sum_j (R_j - a)^2 o'_j^2`` (``R_j`` the scene extrapolated to the edge), so a
   dark gap behind the edge counts little instead of pulling it. It is used only
   where ``B`` matches the frame outside the edge, differs from the intruder inside
   it, and fits the profile within the noise (no loaded or moved grain); next to a
   loaded grain the two-level estimate is used, weighed as the unloaded scene's
   contrast gives it and with the bias of the fringes' ramp across its outer samples
   in its variance (``OUTSIDE_RAMP_BIAS``). ``B`` is
   the tracker's own record of the scene around the bed surface where it has one
   (``_SceneRecord``: the mean of the frames tracked before contact, the pixels
   near the tracked outline left out), else the
   :class:`~photoimpact.stages.flatten.Background`'s static scene (a median of
   opening frames, which, when they run past the impact, still shows the intruder
   just above and below the surface).
4. **The bed surface line.** Where the line crosses a steep fine profile (a flat
   or gently sloping bottom near the surface), the scene is lit background on one
   side and bed on the other, a step far stronger than the intruder's edge against
   the bed. The profile is then modelled as the static scene minus what the
   intruder hides (two constant pieces, lit background and bed, blurred), fitted
   within the probe (``_line_model``): exact for an edge above the line, where
   only lit background is hidden; for an edge below it, each sample beyond the line
   takes the bed's own level from ``B`` less the line's blurred lit background (the
   bed's top layer is darker than the bed a few rows down). A probe whose edge lies
   on the line itself
   (within ``LINE_AMBIGUOUS_PX``) is not used: there the dark bed below the line
   looks like a dark intruder, and the edge's position would rest on the blur's
   shape alone.
5. **Robust Gauss-Newton.** The offsets are the residuals of the outline's rigid
   motion: ``e_i = n_i . (du, dr) + dtheta * n_i . d p_i / d theta``. The 3 x 3
   normal equations are solved with inverse-variance weights (contrast^2 / 5.25
   for the area estimate, the template information for the static model) and Huber
   weights on the standardised residuals, rescaled from their median absolute
   deviation (IRLS); this takes out probes dragged by grain texture or by force
   chains touching the nose. The prediction from the previous frames is a weak
   prior. A parameter that the visible probes leave open is *held* at the
   prediction and the others fitted: the tilt when only a circular arc is in view
   (its rotation about its centre is invisible; u and r then follow from the arc
   with the tilt's stated uncertainty ``THETA_HOLD_SIGMA_RAD``; without a
   prediction the tilt is held at ``THETA_HOLD_DEFAULT_RAD``), the depth while a
   flat bottom lies on the surface line (its uncertainty the extrapolation error
   for ``max_accel_m_s2``). Held parameters are flagged (``theta_held``,
   ``r_held``). The frame is re-sampled at the new pose while the step is larger
   than ``SETTLED_STEP_PX``.
6. **Tracking.** Each frame starts from the linear extrapolation of the previous
   frames plus the mean correction the last ``CARRY_FRAMES`` frames before it
   needed (the extrapolation's error is smooth in time), in batches whose length
   keeps the extrapolation error within the capture profiles' reach for an
   acceleration up to ``max_accel_m_s2``. The per-probe
   work of a batch is one compiled loop (numba). The first frame (or the first
   after the intruder was lost) is found by a coarse search: smooth, uniformly dark
   (bright) blobs of a downsampled frame are matched to the outline by
   point-to-line ICP, and the candidates are refined with wide capture profiles;
   the blob gives only the initial guess.
7. **Visibility.** Probes whose profile leaves the frame are not used; a frame in
   which part of the outline lies outside the image is flagged ``partly_out``. A
   frame without the intruder, or whose visible probes (and held parameters) do
   not fix the pose to ``max_pose_sigma_px`` / ``max_theta_sigma_rad``, has a NaN
   pose and ``visible = False``.

:func:`find_impact` gives the impact instant (``t_s = 0``): the lowest point of
the tilted outline reaches ``bed.surface_row``, from the free-fall parabola of the
frames before; :func:`fit_impact` also gives the speed at impact. :func:`find_stop`
gives the instant after which the intruder stays at rest.

Accuracy and speed on the paper's camera (256 x 584 px, 0.5 mm/px, 40 kHz) are
printed by ``benchmarks/bench_pose.py``.

Examples
--------
>>> from photoimpact.geometry import IntruderGeometry
>>> geom = IntruderGeometry(scene.intruder)                         # doctest: +SKIP
>>> track = track_pose(frames, geom, scene.camera.m_per_px,         # doctest: +SKIP
...                    scene.intruder.appearance, background=bg, fps=scene.camera.fps)
>>> impact_frame, t_s = find_impact(track, geom, scene.camera.m_per_px,
...                                 scene.bed.surface_row, scene.camera.fps)  # doctest: +SKIP
"""

from __future__ import annotations

import copy
import math
from dataclasses import dataclass, fields
from typing import Iterator

import cv2
import numpy as np
from llvmlite import ir
from numba import njit, types
from numba.core import cgutils
from numba.extending import intrinsic
from scipy.spatial import cKDTree
from scipy.special import erf

from ..errors import InputError
from ..geometry import IntruderGeometry
from ..scene import STANDARD_GRAVITY_M_S2
from .flatten import _read_only

# ---------------------------------------------------------------------------
# parameters (every one can be overridden through ``track_pose(**params)``)

#: Number of outline probes aimed at: enough to average the per-probe edge noise
#: (~0.05 px on the synthetic stacks) and the grain texture's scatter (~0.2 px in the
#: bed) down to a few 0.01 px, few enough to cost little (``benchmarks/bench_pose.py``
#: shows the trade-off).
DEFAULT_N_PROBES = 120
#: Bounds on the arc length between probes [px] (denser probes are not independent).
MIN_POINT_SPACING_PX = 1.5
MAX_POINT_SPACING_PX = 8.0
#: Probes closer than this to a corner (or on the rounded tip) are left out [px]:
#: the optics' blur (~1 px) makes the edge there depart from a straight step.
DEFAULT_CORNER_MARGIN_PX = 3.0
#: A stretch of outline that turns by more than this within +-corner margin is a corner [deg].
CORNER_TURN_DEG = 15.0
#: Half length K of a fine edge profile [px]: 2 level samples on each side of a
#: central window of 3 that holds the edge (blurred by ~1 px: pixel, optics, motion).
FINE_HALF_WIDTH_PX = 3
#: Half length of the capture profiles used while the pose may still be off by
#: several pixels (first iteration of a batch, first detection) [px].
CAPTURE_HALF_WIDTH_PX = 7
#: Half length of the profiles of the first refinement after a coarse detection [px].
DETECT_HALF_WIDTH_PX = 11
#: Samples at each end of a profile that give the inside / outside levels.
LEVEL_SAMPLES = 2
#: A probe is used when its contrast is at least this many times the image noise
#: (measured on the frame from the intruder's uniform interior): below that the edge
#: offset is noise, or the outside is a dark gap as dark as a dark intruder.
MIN_CONTRAST_SIGMAS = 8.0
#: Width (Gaussian sigma) of the edge template of the static-scene estimate [px]: a
#: pixel (1/sqrt(12)) and a ~0.6 px optical blur in quadrature. A wrong width only
#: slows the fit's convergence: the template is symmetric.
EDGE_TEMPLATE_SIGMA_PX = 0.7
#: sum_j o'_j^2 of that template on whole-pixel offsets (the information per unit
#: contrast^2), so that contrast thresholds mean the same for both estimates.
EDGE_TEMPLATE_INFO = 0.41
#: Least image noise a profile is weighed with [counts]: the r.m.s. error of rounding to
#: integer counts, 1/sqrt(12). Where the intruder's samples are all equal (a low-noise or
#: saturated frame) the measured noise is 0, and the weights divided by it would not be
#: finite.
QUANTIZATION_NOISE_DN = 1.0 / math.sqrt(12.0)
#: The same for float frames, which SPEC.md scales to a full scale of 1.0: the rounding
#: error of a 16-bit camera's counts at that scale (frames in counts carry noise far
#: above it, so it is the floor only of noiseless frames).
QUANTIZATION_NOISE_FLOAT = QUANTIZATION_NOISE_DN / 65535.0


def quantization_noise(dtype) -> float:
    """Least image noise the pose fit weighs a profile with, for frames of ``dtype``
    (:data:`QUANTIZATION_NOISE_DN` for integer counts, :data:`QUANTIZATION_NOISE_FLOAT`
    for float frames)."""
    return QUANTIZATION_NOISE_DN if np.dtype(dtype).kind in "ui" else QUANTIZATION_NOISE_FLOAT


#: The static scene is trusted outside a probe's edge when it matches the frame there
#: within this fraction of the edge contrast plus ``STATIC_MATCH_SIGMAS`` noise.
STATIC_MATCH_FRACTION = 0.15
STATIC_MATCH_SIGMAS = 5.0
#: ... and only where the samples beyond the edge lie below the bed surface or at most
#: this far above it [px] (the falling intruder covers those rows only in the last
#: few pre-impact frames, so their median is the unloaded scene).
STATIC_ABOVE_SURFACE_PX = 4.0
#: The tracker records the scene around the bed surface itself (``_SceneRecord``) from
#: this many rows above the surface (plus a fine profile's reach) down [px]: what the
#: surface-line model reads above the line (``LINE_MODEL_REACH_PX`` beyond a fine
#: profile, ``LINE_LEVEL_OFFSET_PX`` further).
SCENE_ABOVE_SURFACE_PX = 8.0
#: ... down to this many intruder widths below the surface: the depth the intruder
#: reaches within the opening frames the background's median is taken from (10 ms at
#: 20 kHz, 5 ms at 40 kHz: a few cm at most at the synthetic world's speeds).
SCENE_BELOW_SURFACE_WIDTHS = 0.5
#: Pixels within this distance of the tracked outline are not recorded [px]: the
#: optics' blur (~1 px), the motion during the exposure (< 0.5 px at 6 m/s and 20 kHz,
#: 1 mm/px) and the pose's own error.
SCENE_MASK_MARGIN_PX = 2
#: Frames are recorded only while the outline's lowest point is at least this far
#: above the surface [px]: until contact the bed is unloaded and at rest.
SCENE_CONTACT_GUARD_PX = 1.0
#: Least recorded frames for a pixel's record to replace the background's static
#: scene (the mean of n frames has 1/n of a frame's noise variance).
MIN_SCENE_FRAMES = 3
#: A probe's two-level (or capture) estimate is not used when the bed surface row lies
#: between these offsets along its outward normal [px]: from just inside the edge to
#: the profile's outer end (its half length K) plus the blur beyond it; its
#: static-model estimate may be.
SURFACE_STRADDLE_PX = (0.5, 1.5)
#: Where the bed surface line crosses a fine profile within this many pixels beyond its
#: window, or at most ``LINE_HIDDEN_REACH_PX`` inside the edge (further inside, the
#: intruder hides it beyond the blur), the static model takes the line into account
#: (what the intruder hides is lit background on one side of it and bed on the
#: other) [px] ...
LINE_MODEL_REACH_PX = 2.0
LINE_HIDDEN_REACH_PX = 1.5
#: ... for profiles at least this steep (|n_z|; along flatter ones the line does not
#: make a step, and the plain static model holds).
LINE_MODEL_MIN_NZ = 0.5
#: The two levels on either side of the line are read this far from it [rows]: beyond
#: the optics' blur (~0.7 px).
LINE_LEVEL_OFFSET_PX = 2.0
#: Where the line lies on the hidden side of a profile's edge (a bottom just below it,
#: the intruder covering it), the static model's slope term, from the samples beyond
#: the edge, is faded in from this distance between the line and the nearest of them to
#: this one [rows]: only the line's optical blur (~0.7 px) reaches them, and below it
#: the bed's top layer (grain tops over dark gaps) is texture like the bed's further
#: down. Faded in over the profile's whole reach instead (as for a line beyond the
#: edge), a flat bottom 2-4 px below the line read 0.013 px too deep, the mean of the
#: paper-scale study's ten flat-nose impacts (0.004 and 0.001 px with it), in frames
#: where the bottom alone measures the depth.
HIDDEN_LINE_FADE_PX = (1.0, 2.0)
#: Model error of the line model, as a fraction of the step across the line (per
#: sample, r.m.s., falling off as a Gaussian of ``LINE_MODEL_ERROR_WIDTH_PX`` from the
#: line): its blur is a Gaussian template, not the camera's own spread, and a 2 %
#: misfit of the ~1500-count step is ~30 counts. It enters the fit check and the
#: probe's weight, so an edge near the line weighs what it is worth.
LINE_MODEL_ERROR_FRACTION = 0.02
LINE_MODEL_ERROR_WIDTH_PX = 1.0
#: A probe whose edge comes within this distance of the line is not used [px]: within
#: the blur (~0.7 px) of the line the two edges are not told apart (the bed just below
#: the line is about as dark as a dark intruder, and the edge's position would rest
#: on the blur of the hidden lit background alone); the depth is then held at the
#: prediction where no other probe fixes it. Both the probe's fitted edge and its trial
#: edge are tested: the bed's top layer (curved grain tops, gaps) is darker than the
#: bed's level in the model, and it pulls the fit of an edge just below the line
#: outward, off the line.
LINE_AMBIGUOUS_PX = 0.7
#: A probe's own fit against the line model: the best of a grid of offsets within
#: +-``LINE_FIT_GRID_STEPS * LINE_FIT_GRID_PX`` of the trial edge, then at most
#: ``LINE_FIT_ITERATIONS`` Gauss-Newton steps of at most one grid step each.
LINE_FIT_GRID_PX = 0.1
LINE_FIT_GRID_STEPS = 10
LINE_FIT_ITERATIONS = 4
#: The static-scene model must fit a profile within this many noise sigmas (RMS).
STATIC_FIT_SIGMAS = 3.0
#: Variance of the two-level area estimate in units of (noise / contrast)^2:
#: 3 central samples plus 1.5^2 / 2 for each of the two levels.
AREA_ESTIMATE_VARIANCE = 5.25
#: A loaded grain beyond the edge is not uniform: where its fringes ramp up or down
#: across the profile's outer samples, the two-level area estimate, which takes the
#: level there for the level at the edge, errs by about this factor times the step
#: between the two outermost samples over the contrast [px] (a linear ramp of slope g
#: per px beyond the edge shifts it by (2.5 x 1/2 + 1.5) g / contrast with K = 3:
#: the samples at 0 and +1 px fall short of the outer level by 2.5 g and 1.5 g). It
#: enters the probe's variance, so such a probe weighs what it is worth (a flat
#: bottom just past the bed surface, on the surface grains that light up as it lands:
#: +0.3-0.5 px from a ramp of ~200 counts per px on a contrast of ~1,200).
OUTSIDE_RAMP_BIAS = 2.75
#: Largest disagreement between the area and the 50 %-crossing edge estimates [px].
MAX_ESTIMATE_DISAGREEMENT_PX = 0.5
#: Huber tuning constant (95 % efficiency for Gaussian residuals; Huber 1964).
HUBER_K = 1.345
#: Residuals beyond this many robust standard deviations get zero weight.
REJECT_SIGMAS = 4.0
#: Floor of the robust residual scale [px] (keeps the weights sane on noiseless frames).
MIN_RESIDUAL_SCALE_PX = 0.02
#: IRLS re-weightings per sampling of the frame.
IRLS_ROUNDS = 2
#: Fine Gauss-Newton iterations per batch (each one re-samples the frame). One is
#: enough from a good prediction: the edge estimates are linear in the offset within
#: the fine window, so a step leaves a few % of the error it corrects; frames whose
#: step was large get more (``SETTLED_STEP_PX``).
FINE_ITERATIONS = 1
#: A frame is converged when the last pose step is below this [px] (and the same
#: displacement at the outline's extremity for theta); otherwise it is redone.
CONVERGED_STEP_PX = 0.05
#: With the prediction as prior, a frame still carries the track when its last step
#: is below this [px] (probes switching on and off near the bed surface can keep the
#: fit from settling; such a frame is not reported, see ``converged_step_px``).
TRACK_STEP_PX = 0.5
#: Frames whose last step exceeds this [px] get up to ``EXTRA_ITERATIONS`` more fine
#: iterations (alone), so that the result hardly depends on where the fit started. A
#: fine step leaves 4-10 % of the error it corrects (the estimates' gain within the
#: fine window; <= 10 % in 90 % of the frames on ``benchmarks/bench_pose.py``'s stacks),
#: and what it leaves is a lag in a deceleration, the same from frame to frame: 0.03 px
#: (1.22 fine steps per frame instead of 1.42) hardly moves the poses' RMS error
#: (+1 %) but reads the deceleration further off (``photoimpact bench``: az 1.7 ->
#: 2.3 %, vz 0.03 -> 0.05 %); so does a bound relative to the pose's standard error.
SETTLED_STEP_PX = 0.02
EXTRA_ITERATIONS = 4
#: Frames of a batch start from the prediction plus the mean correction the last this
#: many frames before them needed: the linear extrapolation's error is smooth in time
#: (its noise, ~0.02 px half a batch ahead of 8 frames of ~0.008 px, and the
#: acceleration), so the fine step starts closer and fewer frames need another one. The
#: mean of 4 has half a frame's noise and lags the error's drift by 2.5 frames.
CARRY_FRAMES = 4
#: Weight of the prediction as a prior of the fit, in units of one median probe:
#: (0.1 px / 1 px)^2, a probe of ~0.1 px error against a prediction good to ~1 px.
PRIOR_WEIGHT = 0.01
#: Least number of consistent probes for a pose.
MIN_PROBES = 12
#: Least fraction of the in-frame probes that must be consistent for a pose.
MIN_INLIER_FRACTION = 0.4
#: Largest standard error of u, r (and of theta times the half width) with which a
#: frame still carries the track forward [px].
MAX_TRACK_SIGMA_PX = 1.0
#: Largest standard errors of a reported pose: u, r [px] and theta [rad]. Frames the
#: visible part of the outline does not pin down better (e.g. only a circular nose in
#: view, whose rotation about its centre is invisible) are reported as NaN.
MAX_POSE_SIGMA_PX = 0.1
MAX_THETA_SIGMA_RAD = math.radians(0.1)
#: Flags of the parameters a fit holds at the prediction (``_step_kernel``'s ``hold``).
HOLD_THETA = 1
HOLD_DEPTH = 2
#: ... and the flag that the prediction's tilt is no measurement (it was held): the fit
#: then takes no prior on the tilt, so that a held value does not pull the first
#: frames that measure it again.
PRIOR_NO_THETA = 4
#: The depth is held at the prediction only where its measurement is worse than this
#: [px] (three times a typical frame's, ``benchmarks/bench_pose.py``) ...
DEPTH_HOLD_MIN_SIGMA_PX = 0.03
#: ... and than this many times the prediction's uncertainty (which bounds only the
#: extrapolation error of the acceleration, not the history's own noise).
DEPTH_HOLD_RATIO = 2.0
#: Tilt held when the visible outline does not fix it and there is no prediction
#: (a first detection) [rad]: the intruders are released upright.
THETA_HOLD_DEFAULT_RAD = 0.0
#: Standard uncertainty stated for a held tilt [rad]: the synthetic world releases the
#: intruders within ~1 deg of upright (issue 3: ``initial_tilt_rad``) and in free fall
#: nothing turns them; twice that covers the real drops' release.
THETA_HOLD_SIGMA_RAD = math.radians(2.0)
#: Most frames tracked together in one batch (a batch costs ~0.5 ms of bookkeeping
#: besides its frames' ~30-60 us each).
DEFAULT_BATCH_FRAMES = 64
#: Bound on the intruder's acceleration used to size batches [m/s^2]: impacts at
#: 2-6 m/s stop within 5-25 cm (the synthetic world's range, issue 3), a mean
#: deceleration below ~200 m/s^2; peaks at impact are a few times larger. A frame
#: that the prediction misses anyway is redone alone with a capture step.
DEFAULT_MAX_ACCEL_M_S2 = 800.0
#: Largest prediction error allowed when sizing a batch with a capture step first [px]
#: (well inside the capture window); a third of it without (the fine profiles' reach).
MAX_PREDICTION_ERROR_PX = 1.5
#: Frames of history used to extrapolate the pose.
PREDICTION_HISTORY_FRAMES = 8
#: A chunk that follows a tracked frame needs only the rows around the outline
#: (:meth:`PoseTracker.rows_needed`): those the predicted outline covers, a capture
#: profile's reach beyond them and this much more [px] (the prediction's linear
#: extrapolation overshoots a decelerating intruder by ~8 px over 128 frames at
#: ``DEFAULT_MAX_ACCEL_M_S2``, and an undershoot is bounded by the last tracked pose,
#: which the window also covers) ...
WINDOW_SLACK_PX = 12.0
#: ... and the tracked poses must keep a capture profile's reach plus this much [px]
#: inside it (:meth:`PoseTracker.within_rows`); a chunk that does not is tracked again
#: from whole frames.
WINDOW_CHECK_SLACK_PX = 4.0
#: A window of more than this fraction of the frame's rows is read whole.
WINDOW_MAX_FRACTION = 0.8
#: Coarse detection works on frames downsampled so the intruder is about this wide [px].
DETECT_WIDTH_PX = 40.0
#: Least visible area, as a fraction of the intruder's, for a detection.
DEFAULT_MIN_VISIBLE_FRACTION = 0.05
#: A blob larger than this many intruder areas is not the intruder (a dim patch of bed).
DETECT_MAX_AREA_FACTOR = 1.6
#: Detection thresholds, as fractions of the way from the frame's extreme level (the
#: intruder's) to its typical level: several, because without a background the light
#: may vary across the frame by more than the contrast of the intruder's surroundings.
DETECT_THRESHOLD_FRACTIONS = (0.5, 0.3, 0.15)
#: A blob is the intruder only if the frame is smooth inside it (see ``_uniform``):
#: camera noise gives a few % (6 % on the synthetic dark intruder's ~180 counts, 2 %
#: on the bright one), a dim patch of grains and gaps 15-20 % after the optics' blur,
#: with differences that grow with distance (ratio 1.4-2.4; noise: ~1.0-1.2).
DETECT_SMOOTH_QUANTILE = 0.9
DETECT_MAX_ROUGHNESS = 0.1
DETECT_MAX_NOISE_ROUGHNESS = 0.5
DETECT_NOISE_LIKE_RATIO = 1.25
#: Fewest pixels for the smoothness test.
DETECT_MIN_SMOOTH_SAMPLES = 50
#: Largest blobs examined per threshold.
DETECT_BLOBS_PER_THRESHOLD = 2
#: After a frame without the intruder, the search is repeated only once the frame has
#: changed by more than this fraction of its level range (over enough pixels).
MISS_CHANGE_FRACTION = 0.15
#: ... or at the latest this many frames after the last search.
MISS_RETRY_FRAMES = 50
#: A first detection must have this fraction of its in-frame probes consistent.
DETECT_MIN_INLIER_FRACTION = 0.7
#: Candidates of a detection refined before giving up on the frame.
DETECT_MAX_CANDIDATES = 6
#: Tilts tried as starting points of the coarse ICP when theta = 0 does not fit [rad].
DETECT_THETAS_RAD = (0.0, math.radians(15.0), math.radians(-15.0), math.radians(30.0),
                     math.radians(-30.0))
#: ICP iterations of the coarse detection.
ICP_ITERATIONS = 30
#: The ICP's nearest-neighbour queries search no further than this factor times the
#: match reach: a hair beyond it, so that a match exactly at the reach is still found
#: (the tree compares squared distances against the bound's square), ~2x faster.
ICP_BOUND_FACTOR = 1.0 + 1e-9


# ---------------------------------------------------------------------------
# result


@dataclass
class PoseTrack:
    """Pose of the intruder in every frame.

    Attributes
    ----------
    u_px, r_px : ndarray of float64
        Column and row of the centre of mass of the outline [px]; NaN where not found.
    theta_rad : ndarray of float64
        Tilt (SPEC.md sign) [rad]; NaN where not found.
    residual : ndarray of float64
        RMS of the edge residuals of the consistent probes [px] (NaN where not found).
    partly_out : ndarray of bool
        Part of the outline lies outside the frame (only the visible probes were used).
    visible : ndarray of bool
        The pose was measured in this frame.
    n_probes : ndarray of int
        Probes that carried the fit.
    sigma_u_px, sigma_r_px, sigma_theta_rad : ndarray of float64
        Standard errors of the pose from the fit's normal equations; where the tilt
        was held, ``THETA_HOLD_SIGMA_RAD`` and what it implies for u and r added.
    theta_held : ndarray of bool
        The visible outline did not fix the tilt (e.g. only a circular nose in view):
        theta was held at the prediction from the previous frames (or at
        ``THETA_HOLD_DEFAULT_RAD`` without any) and u, r fitted to the visible edges.
    r_held : ndarray of bool
        The visible outline did not fix the depth (a flat bottom on the bed surface
        line, where the two edges coincide): r was held at the prediction from the
        previous frames, whose uncertainty (the extrapolation error for an
        acceleration of ``max_accel_m_s2``) is ``sigma_r_px``.
    """

    u_px: np.ndarray
    r_px: np.ndarray
    theta_rad: np.ndarray
    residual: np.ndarray
    partly_out: np.ndarray
    visible: np.ndarray
    n_probes: np.ndarray
    sigma_u_px: np.ndarray
    sigma_r_px: np.ndarray
    sigma_theta_rad: np.ndarray
    theta_held: np.ndarray
    r_held: np.ndarray

    @classmethod
    def empty(cls, n: int) -> "PoseTrack":
        """A track of ``n`` frames with nothing found."""
        nan = lambda: np.full(n, np.nan)  # noqa: E731
        return cls(nan(), nan(), nan(), nan(), np.zeros(n, bool), np.zeros(n, bool),
                   np.zeros(n, np.int64), nan(), nan(), nan(), np.zeros(n, bool),
                   np.zeros(n, bool))

    @classmethod
    def concatenate(cls, parts: list["PoseTrack"]) -> "PoseTrack":
        """Join tracks of consecutive frame ranges."""
        if not parts:
            return cls.empty(0)
        return cls(**{f.name: np.concatenate([getattr(p, f.name) for p in parts])
                      for f in fields(cls)})

    def __len__(self) -> int:
        return len(self.u_px)

    def __getitem__(self, index) -> "PoseTrack":
        return PoseTrack(**{f.name: getattr(self, f.name)[index] for f in fields(self)})


# ---------------------------------------------------------------------------
# outline probes


@dataclass(frozen=True)
class OutlineProbes:
    """Probe points on the outline, body frame, pixels.

    Attributes
    ----------
    points : ndarray, shape (N, 2)
        (x, z) of each probe relative to the centre of mass [px].
    normals : ndarray, shape (N, 2)
        Outward unit normals.
    vertices : ndarray, shape (V, 2)
        The outline polygon [px] (for the partly-out test and the coarse search).
    dense_points, dense_normals : ndarray
        Probes about every pixel with no corner exclusion (coarse ICP).
    half_width_px : float
        Half the intruder's width [px], the lever arm that scales theta.
    """

    points: np.ndarray
    normals: np.ndarray
    vertices: np.ndarray
    dense_points: np.ndarray
    dense_normals: np.ndarray
    half_width_px: float


def _resample_outline(poly: np.ndarray, spacing: float, margin: float | None,
                      corner_turn_rad: float) -> tuple[np.ndarray, np.ndarray]:
    """Points at equal arc length on a closed polygon, with outward normals.

    Points within ``margin`` (arc length) of a stretch that turns by more than
    ``corner_turn_rad`` are left out (no exclusion when ``margin`` is None).
    """
    a = poly
    b = np.roll(poly, -1, axis=0)
    t = b - a
    seg_len = np.hypot(t[:, 0], t[:, 1])
    keep = seg_len > 1e-12
    a, t, seg_len = a[keep], t[keep], seg_len[keep]
    normal = np.stack([-t[:, 1], t[:, 0]], axis=1) / seg_len[:, None]
    mids = a + 0.5 * t
    centroid = poly.mean(axis=0)
    if np.sum(np.einsum("ij,ij->i", normal, mids - centroid) * seg_len) < 0:
        normal = -normal
    s_start = np.concatenate([[0.0], np.cumsum(seg_len)[:-1]])
    perimeter = float(seg_len.sum())
    n = max(8, int(round(perimeter / spacing)))
    s = (np.arange(n) + 0.5) * perimeter / n
    seg = np.searchsorted(s_start, s, side="right") - 1
    pts = a[seg] + ((s - s_start[seg]) / seg_len[seg])[:, None] * t[seg]
    nrm = normal[seg]
    if margin is not None:
        # turning angle at each vertex (from segment k-1 to k), at arc position s_start[k]
        ang = np.arctan2(t[:, 1], t[:, 0])
        turn = np.abs(np.angle(np.exp(1j * (ang - np.roll(ang, 1)))))
        # total turning within +-margin of each point (periodic arc distance)
        d = np.abs(s[:, None] - s_start[None, :])
        d = np.minimum(d, perimeter - d)
        local_turn = (turn[None, :] * (d <= margin)).sum(axis=1)
        ok = local_turn <= corner_turn_rad
        pts, nrm = pts[ok], nrm[ok]
    return pts, nrm


def outline_probes(geom: IntruderGeometry, m_per_px: float, *,
                   point_spacing_px: float | None = None,
                   corner_margin_px: float = DEFAULT_CORNER_MARGIN_PX) -> OutlineProbes:
    """Probe points along the scene's outline, in the body frame, in pixels.

    Parameters
    ----------
    geom : IntruderGeometry
        The intruder (its ``outline_body`` is the one outline used).
    m_per_px : float
        Scale [m/px].
    point_spacing_px : float, optional
        Arc length between probes [px]; by default the perimeter over
        ``DEFAULT_N_PROBES``, within [``MIN_POINT_SPACING_PX``, ``MAX_POINT_SPACING_PX``].
    corner_margin_px : float
        Probes this close to a corner are left out [px].

    Returns
    -------
    OutlineProbes
    """
    poly = np.asarray(geom.outline_body, float) / m_per_px
    if point_spacing_px is None:
        perimeter = float(np.sum(np.hypot(*(np.roll(poly, -1, axis=0) - poly).T)))
        point_spacing_px = min(max(perimeter / DEFAULT_N_PROBES, MIN_POINT_SPACING_PX),
                               MAX_POINT_SPACING_PX)
    pts, nrm = _resample_outline(poly, point_spacing_px, corner_margin_px,
                                 math.radians(CORNER_TURN_DEG))
    dpts, dnrm = _resample_outline(poly, max(1.0, point_spacing_px / 4.0), None, 0.0)
    return OutlineProbes(points=pts, normals=nrm, vertices=poly, dense_points=dpts,
                         dense_normals=dnrm, half_width_px=0.5 * geom.width_m / m_per_px)


def _rotate(body: np.ndarray, theta: np.ndarray) -> np.ndarray:
    """Body (x, z) -> world orientation for each theta; body (N, 2), theta (B,) -> (B, N, 2).

    The same map as :func:`photoimpact.geometry.rotation_matrix`, vectorised over frames.
    """
    c, s = np.cos(theta)[:, None], np.sin(theta)[:, None]
    x, z = body[None, :, 0], body[None, :, 1]
    return np.stack([x * c + z * s, -x * s + z * c], axis=-1)


# ---------------------------------------------------------------------------
# the robust Gauss-Newton step (compiled)
#
# Written as one compiled loop rather than vectorised numpy: per frame it touches only
# ~100 probes x 7 samples, so numpy's per-call overhead (~100 array operations per
# step) dominated; compiled, a frame costs a few microseconds.

@intrinsic
def _prefetch(typingctx, arr, k, r, c):
    """Hint the CPU to fetch ``arr[k, r, c]`` into its caches (LLVM's prefetch; no
    effect on results).

    Written out because numba has no prefetch: the kernel's samples of a frame are
    scattered along the outline, and a frame not yet in the caches costs it a memory
    round trip every few samples; fetched while the previous frame is worked on,
    they are there when needed."""
    sig = types.void(arr, k, r, c)

    def codegen(context, builder, signature, args):
        aryty = signature.args[0]
        ary = context.make_array(aryty)(context, builder, args[0])
        idx = [context.cast(builder, v, t, types.intp)
               for v, t in zip(args[1:], signature.args[1:])]
        ptr = cgutils.get_item_pointer(context, builder, aryty, ary, idx, wraparound=False)
        i8p = ir.IntType(8).as_pointer()
        i32 = ir.IntType(32)
        fnty = ir.FunctionType(ir.VoidType(), [i8p, i32, i32, i32])
        fn = cgutils.get_or_insert_function(builder.module, fnty, "llvm.prefetch.p0")
        # read, highest locality, data cache
        builder.call(fn, [builder.bitcast(ptr, i8p), ir.Constant(i32, 0), ir.Constant(i32, 3),
                          ir.Constant(i32, 1)])
        return context.get_dummy_value()
    return sig, codegen


@njit(cache=True, nogil=True)
def _prefetch_profiles(frames, k, pose, pts, nrm, half_width):
    """Prefetch the pixels the fine profiles of frame ``frames[k]`` at ``pose`` (3,)
    will read (see :func:`_prefetch`)."""
    h, w = frames.shape[1], frames.shape[2]
    c = math.cos(pose[2])
    s = math.sin(pose[2])
    for i in range(pts.shape[0]):
        px = pts[i, 0] * c + pts[i, 1] * s + pose[0]
        pz = pts[i, 1] * c - pts[i, 0] * s + pose[1]
        nx = nrm[i, 0] * c + nrm[i, 1] * s
        nz = nrm[i, 1] * c - nrm[i, 0] * s
        for j in range(-half_width, half_width + 1, 2):
            u = px + j * nx
            r = pz + j * nz
            if u >= 0.0 and r >= 0.0 and u <= w - 1 and r <= h - 2:
                _prefetch(frames, k, int(r), int(u))
                _prefetch(frames, k, int(r) + 1, int(u))


@njit(cache=True, nogil=True)
def _bilinear(img, u, r):
    """Bilinear interpolation of ``img`` at (u, r) inside [0, W-1] x [0, H-1]."""
    h, w = img.shape
    u0 = min(int(math.floor(u)), w - 2)
    r0 = min(int(math.floor(r)), h - 2)
    fu = u - u0
    fr = r - r0
    top = (1.0 - fu) * img[r0, u0] + fu * img[r0, u0 + 1]
    bot = (1.0 - fu) * img[r0 + 1, u0] + fu * img[r0 + 1, u0 + 1]
    return (1.0 - fr) * top + fr * bot


@njit(cache=True, nogil=True)
def _solve3(a, g, out):
    """Solve the symmetric 3 x 3 system ``a x = g`` into ``out`` by the adjugate;
    returns the determinant (the inverse is ``adj / det``, written into ``a``). A
    singular system (determinant exactly 0: e.g. every match on one straight edge)
    leaves ``a`` as it was, fills ``out`` with NaN and returns 0.

    Written out: numba's LAPACK calls cost more than the whole 3 x 3 algebra."""
    c00 = a[1, 1] * a[2, 2] - a[1, 2] * a[2, 1]
    c01 = a[1, 2] * a[2, 0] - a[1, 0] * a[2, 2]
    c02 = a[1, 0] * a[2, 1] - a[1, 1] * a[2, 0]
    det = a[0, 0] * c00 + a[0, 1] * c01 + a[0, 2] * c02
    if det == 0.0:
        for k in range(3):
            out[k] = np.nan
        return 0.0
    c10 = a[0, 2] * a[2, 1] - a[0, 1] * a[2, 2]
    c11 = a[0, 0] * a[2, 2] - a[0, 2] * a[2, 0]
    c12 = a[0, 1] * a[2, 0] - a[0, 0] * a[2, 1]
    c20 = a[0, 1] * a[1, 2] - a[0, 2] * a[1, 1]
    c21 = a[0, 2] * a[1, 0] - a[0, 0] * a[1, 2]
    c22 = a[0, 0] * a[1, 1] - a[0, 1] * a[1, 0]
    inv = 1.0 / det
    a[0, 0], a[0, 1], a[0, 2] = c00 * inv, c10 * inv, c20 * inv
    a[1, 0], a[1, 1], a[1, 2] = c01 * inv, c11 * inv, c21 * inv
    a[2, 0], a[2, 1], a[2, 2] = c02 * inv, c12 * inv, c22 * inv
    for k in range(3):
        out[k] = a[k, 0] * g[0] + a[k, 1] * g[1] + a[k, 2] * g[2]
    return det


@njit(cache=True, nogil=True)
def _median_of(x, n):
    """Median of the first ``n`` entries of ``x`` (NaN for none)."""
    if n == 0:
        return np.nan
    return np.median(x[:n])



@njit(cache=True, nogil=True)
def _bed_levels(stat, s0, lv_lo, lv_hi, half_width, c_s, out):
    """The level of the bed piece at each sample of a profile crossed by the surface line at
    ``s0`` (``c_s``: the template ``o`` at ``j - s0``), for :func:`_line_model`: beyond
    the line the static scene less the line's blurred lit background,
    ``(S_j - lv_lo (1 - o(j - s0))) / o(j - s0)``, instead of one level for the whole
    bed (its top layer, curved grain tops and gaps, is darker than ``lv_hi``, read two
    rows further, and the sample at the edge reads it: at the true pose of a flat bottom
    0.9-1.1 px below the line, default study's camera, probes read +0.04 to +0.12 px
    outward with one level, -0.07 to +0.05 with this); ``lv_hi`` elsewhere. Depends on
    the probe alone, not on the trial edge, so it is computed once a probe."""
    for j in range(2 * half_width + 1):
        if float(j - half_width) >= s0 and np.isfinite(stat[j]):
            out[j] = (stat[j] - lv_lo * (1.0 - c_s[j])) / c_s[j]
        else:
            out[j] = lv_hi


@njit(cache=True, nogil=True)
def _line_model(stat, a, e, s0, air_first, lv_lo, lv_hi, lv_bed, half_width, c_s, c_e, deriv,
                mod, cd):
    """Profile model of an edge at offset ``e`` near the bed surface line at ``s0``.

    On either side of the line the scene is air (lit background) and bed, so what
    the intruder hides near the edge (offsets below ``e``) and what shows beyond it
    are two constant pieces each, ``lv_lo`` below ``s0`` and ``lv_hi`` above it.
    Beyond the edge the static scene itself gives what shows (``S_j``, blurred as the
    frame is): ``p_j = S_j - H_j + a (1 - o(j - e))``, ``H_j`` the blurred hidden
    pieces; on and inside the edge too where only lit background is hidden (smooth,
    so that is exact); else (hidden grain texture would enter ``S_j``)
    ``p_j = a (1 - o(j - e)) + V_j``, ``V_j`` the blurred visible pieces; with the line
    inside the edge, each sample takes the visible piece's level ``lv_bed[j]``
    (:func:`_bed_levels`). ``c_s`` and
    ``c_e`` are the template ``o`` at ``j - s0`` and ``j - e``. Writes the model into
    ``mod`` and, with ``deriv``, ``-d mod / d e`` into ``cd``.
    """
    n_s = 2 * half_width + 1
    norm = 1.0 / (math.sqrt(2.0 * math.pi) * EDGE_TEMPLATE_SIGMA_PX)
    beyond = s0 > e                       # the line lies beyond the edge
    hid_air = beyond and air_first        # only lit background hidden
    lv_edge = lv_lo if beyond else lv_hi  # what the edge uncovers as it moves
    for j in range(n_s):
        oj = float(j - half_width)
        lv_j = lv_edge
        if beyond:
            hid = lv_lo * (1.0 - c_e[j])
            shown = lv_lo * (c_e[j] - c_s[j]) + lv_hi * c_s[j]
        else:
            hid = lv_lo * (1.0 - c_s[j]) + lv_hi * (c_s[j] - c_e[j])
            lv_j = lv_bed[j]
            shown = lv_j * c_e[j]
        if (oj >= e + 1.0 or hid_air) and np.isfinite(stat[j]):
            mod[j] = stat[j] - hid + a * (1.0 - c_e[j])
        else:
            mod[j] = a * (1.0 - c_e[j]) + shown
        if deriv:
            cd[j] = (lv_j - a) * norm * math.exp(
                -0.5 * ((oj - e) / EDGE_TEMPLATE_SIGMA_PX) ** 2)


@njit(cache=True, nogil=True)
def _template_at(half_width, e, out):
    """The edge template ``o(j - e)`` at the profile's offsets ``j`` into ``out``."""
    k = 1.0 / (math.sqrt(2.0) * EDGE_TEMPLATE_SIGMA_PX)
    for j in range(2 * half_width + 1):
        out[j] = 0.5 * (1.0 + math.erf((j - half_width - e) * k))


@njit(cache=True, nogil=True)
def _step_kernel(frames, frame_idx, static, has_static, pose, prior, has_prior, hold, pts, nrm,
                 lever, half_width, area, polarity, surface_row, has_surface, black_level,
                 tmpl, dtmpl, min_contrast_sigmas, min_probes, min_inlier_fraction,
                 out_delta, out_sigma, out_free, out_sens, out_rms, out_nin, out_nvis, out_ok,
                 out_probe, carry, out_carry, quant_noise):
    """One sampling of each frame at its trial pose and the robust solve; see
    :meth:`_Fitter.step` for the method. Entry ``b`` is frame ``frames[frame_idx[b]]``
    at ``pose[b]``; the parameters flagged in ``hold[b]`` (``HOLD_THETA``,
    ``HOLD_DEPTH``) are held and only the others solved for. Results go to the
    ``out_*`` arrays; ``out_probe`` (B, N, 3), when it has that shape, receives each
    probe's offset, weight and kind (0 unused, 1 two-level, 2 static model, 3 static
    model with the surface line) for diagnosis. With ``carry`` (consecutive frames
    from one prediction) each frame starts from its pose plus the mean correction of
    the last ``CARRY_FRAMES`` solved frames before it (written to ``out_carry``;
    ``pose`` is changed in place), ``out_delta`` the step from there."""
    nb = pose.shape[0]
    n = pts.shape[0]
    ns = LEVEL_SAMPLES
    n_s = 2 * half_width + 1
    h, w = frames.shape[1], frames.shape[2]
    prof = np.empty((n, n_s))
    stat = np.empty(n_s)
    mod = np.empty(n_s)
    cd = np.empty(n_s)
    c_s = np.empty(n_s)
    c_e = np.empty(n_s)
    lv_bed = np.empty(n_s)
    # the template at the line fit's grid of offsets, by whole grid steps
    grid_per_px = int(round(1.0 / LINE_FIT_GRID_PX))
    grid_mid = half_width * grid_per_px + LINE_FIT_GRID_STEPS
    grid_tmpl = np.empty(2 * grid_mid + 1)
    for q in range(2 * grid_mid + 1):
        grid_tmpl[q] = 0.5 * (1.0 + math.erf((q - grid_mid) * LINE_FIT_GRID_PX
                                             / (math.sqrt(2.0) * EDGE_TEMPLATE_SIGMA_PX)))
    rx = np.empty(n)
    rz = np.empty(n)
    nx = np.empty(n)
    nz = np.empty(n)
    inframe = np.zeros(n, np.bool_)
    e = np.zeros(n)
    wgt0 = np.zeros(n)
    ok = np.zeros(n, np.bool_)
    contrast = np.zeros(n)
    scratch = np.empty(n)
    res = np.zeros(n)
    wts = np.zeros(n)
    a_mat = np.zeros((3, 3))
    gvec = np.zeros(3)
    sol = np.zeros(3)
    probe_out = out_probe.shape[0] == nb and out_probe.shape[1] == n
    # corrections of the last solved frames (the prediction's error, smooth in time)
    corr = np.zeros((CARRY_FRAMES, 3))
    n_corr = 0
    for b in range(nb):
        img = frames[frame_idx[b]]
        k_corr = min(n_corr, CARRY_FRAMES)
        for q in range(3):
            cq = 0.0
            if carry and k_corr > 0:
                for t in range(k_corr):
                    cq += corr[t, q]
                cq /= k_corr
            out_carry[b, q] = cq
            pose[b, q] += cq
        if b + 1 < nb:
            _prefetch_profiles(frames, frame_idx[b + 1], pose[b + 1], pts, nrm, half_width)
        c = math.cos(pose[b, 2])
        s = math.sin(pose[b, 2])
        n_vis = 0
        # --- profiles
        for i in range(n):
            # body -> world (photoimpact.geometry.rotation_matrix)
            rx[i] = pts[i, 0] * c + pts[i, 1] * s
            rz[i] = pts[i, 1] * c - pts[i, 0] * s
            nx[i] = nrm[i, 0] * c + nrm[i, 1] * s
            nz[i] = nrm[i, 1] * c - nrm[i, 0] * s
            px = rx[i] + pose[b, 0]
            pz = rz[i] + pose[b, 1]
            du = abs(half_width * nx[i])
            dr = abs(half_width * nz[i])
            inframe[i] = (px - du >= 0.0) and (px + du <= w - 1) and (pz - dr >= 0.0) \
                and (pz + dr <= h - 1)
            if inframe[i]:
                n_vis += 1
                for j in range(n_s):
                    o = j - half_width
                    prof[i, j] = _bilinear(img, px + o * nx[i], pz + o * nz[i])
        # image noise from the two innermost samples (both on the uniform intruder)
        m = 0
        for i in range(n):
            if inframe[i]:
                scratch[m] = abs(prof[i, 0] - prof[i, 1])
                m += 1
        noise = 1.4826 / math.sqrt(2.0) * _median_of(scratch, m)
        if not np.isfinite(noise):
            noise = np.inf
        # (at least the quantisation's: identical integer samples are no noiseless image;
        # quantization_noise(dtype))
        noise = max(noise, quant_noise)
        # --- edge offsets
        m = 0
        for i in range(n):
            ok[i] = False
            e[i] = 0.0
            wgt0[i] = 0.0
            if not inframe[i]:
                continue
            a = 0.0
            bb = 0.0
            for j in range(ns):
                a += prof[i, j]
                bb += prof[i, n_s - 1 - j]
            a /= ns
            bb /= ns
            cst = polarity * (bb - a)
            contrast[i] = cst
            ok_loc = False
            e_loc = 0.0
            if cst > 0.0:
                inv = 1.0 / (bb - a)
                if area:
                    total = 0.0
                    for j in range(ns, n_s - ns):
                        total += (prof[i, j] - a) * inv
                    off = (half_width - ns + 0.5) - total
                    q0 = (prof[i, half_width] - a) * inv
                    qm = (prof[i, half_width - 1] - a) * inv
                    qp = (prof[i, half_width + 1] - a) * inv
                    if q0 <= 0.5:
                        rising = qp > 0.5
                        den = qp - q0
                    else:
                        rising = qm < 0.5
                        den = q0 - qm
                    if rising and den != 0.0:
                        cross = (0.5 - q0) / den
                        ok_loc = (abs(off - cross) <= MAX_ESTIMATE_DISAGREEMENT_PX
                                  and abs(off) <= half_width - ns - 0.5)
                        e_loc = off
                else:
                    best = np.inf
                    for j in range(n_s - 1):
                        d0 = (prof[i, j] - a) * inv - 0.5
                        d1 = (prof[i, j + 1] - a) * inv - 0.5
                        if d0 <= 0.0 and d1 > 0.0:
                            pos = (j - half_width) - d0 / (d1 - d0)
                            if abs(pos) < best:
                                best = abs(pos)
                                e_loc = pos
                    ok_loc = best < np.inf
            pz = rz[i] + pose[b, 1]
            if has_surface:
                # the bed surface line within the profile beyond the edge drags the
                # two-level estimates and, in a capture profile, is the stronger edge
                # (the static model below knows the line)
                ra = pz - SURFACE_STRADDLE_PX[0] * nz[i]
                rb = pz + (half_width + SURFACE_STRADDLE_PX[1]) * nz[i]
                if min(ra, rb) <= surface_row + 0.5 and max(ra, rb) >= surface_row - 0.5:
                    ok_loc = False
            ok_loc = ok_loc and cst >= min_contrast_sigmas * noise
            w_i = cst * cst / AREA_ESTIMATE_VARIANCE if ok_loc else 0.0
            e_i = e_loc
            use = False
            line = False
            near_line = False
            # the static model can only be used in the bed (and a few rows above it) or
            # where the surface line is within reach (the conditions on ``in_bed`` and
            # ``line`` below): elsewhere it is not evaluated at all
            cst_static = np.inf     # the unloaded scene's contrast at this edge, if known
            r_min = np.inf
            for j in range(half_width + 1, n_s):
                r_min = min(r_min, pz + (j - half_width) * nz[i])
            reach_line = False
            if has_surface and abs(nz[i]) >= LINE_MODEL_MIN_NZ:
                s0 = (surface_row - pz) / nz[i]
                reach_line = -LINE_HIDDEN_REACH_PX <= s0 <= half_width + LINE_MODEL_REACH_PX
            if area and has_static and (reach_line
                                        or r_min >= surface_row - STATIC_ABOVE_SURFACE_PX):
                px = rx[i] + pose[b, 0]
                for j in range(n_s):
                    o = j - half_width
                    stat[j] = _bilinear(static, px + o * nx[i], pz + o * nz[i])
                # the profile's model at the trial edge (mod) and its derivative with
                # respect to the edge offset (-cd)

                if has_surface and abs(nz[i]) >= LINE_MODEL_MIN_NZ:
                    s0 = (surface_row - pz) / nz[i]   # offset of the surface line
                    if -LINE_HIDDEN_REACH_PX <= s0 <= half_width + LINE_MODEL_REACH_PX:
                        # levels on either side of the line, beyond the blur: the lit
                        # background above it (air) and the bed below it (at least
                        # the first sample beyond the edge)
                        off_air = s0 - LINE_LEVEL_OFFSET_PX / nz[i]
                        off_bed = s0 + LINE_LEVEL_OFFSET_PX / nz[i]
                        if nz[i] > 0.0:
                            off_bed = max(off_bed, 1.0)
                        lvl_air = _bilinear(static, px + off_air * nx[i], pz + off_air * nz[i])
                        lvl_bed = _bilinear(static, px + off_bed * nx[i], pz + off_bed * nz[i])
                        line = np.isfinite(lvl_air) and np.isfinite(lvl_bed)
                if line:
                    # the bed surface line within reach: on either side of it the scene
                    # is air (lit background) and bed, so what the intruder hides near
                    # the edge and what shows beyond it are two constant pieces each.
                    # Beyond the edge the static scene itself gives what shows (S_j,
                    # blurred as the frame is): p_j = S_j - H_j + a (1 - o_j), H_j the
                    # blurred hidden pieces; on and inside the edge too where only lit
                    # background is hidden; else (hidden grain texture would enter
                    # S_j) p_j = a (1 - o_j) + V_j, V_j the blurred visible pieces.
                    if nz[i] > 0.0:
                        lv_lo = lvl_air    # offsets below s0 (above the line)
                        lv_hi = lvl_bed
                    else:
                        lv_lo = lvl_bed
                        lv_hi = lvl_air
                    # the pieces switch where the edge passes the line, and the fit
                    # can have a second minimum on its other side: the offset is fitted
                    # within the probe (the best of a grid, then Gauss-Newton steps on
                    # the same samples), so that it does not depend on the trial pose
                    e_ln = 0.0
                    best = np.inf
                    _template_at(half_width, s0, c_s)
                    _bed_levels(stat, s0, lv_lo, lv_hi, half_width, c_s, lv_bed)
                    # (a second minimum only where the line is within the grid's reach)
                    n_grid = LINE_FIT_GRID_STEPS if abs(s0) <= LINE_FIT_GRID_STEPS \
                        * LINE_FIT_GRID_PX + LINE_AMBIGUOUS_PX else -1
                    for g in range(-n_grid, n_grid + 1):
                        e_g = g * LINE_FIT_GRID_PX
                        # the template on the grid: a table lookup (offsets j - e_g are
                        # whole multiples of the grid step)
                        for j in range(n_s):
                            c_e[j] = grid_tmpl[(j - half_width) * grid_per_px - g + grid_mid]
                        _line_model(stat, a, e_g, s0, nz[i] > 0.0, lv_lo, lv_hi, lv_bed, half_width,
                                    c_s, c_e, False, mod, cd)
                        sse = 0.0
                        for j in range(n_s):
                            sse += (prof[i, j] - mod[j]) ** 2
                        if sse < best:
                            best = sse
                            e_ln = e_g
                    for it in range(LINE_FIT_ITERATIONS):
                        _template_at(half_width, e_ln, c_e)
                        _line_model(stat, a, e_ln, s0, nz[i] > 0.0, lv_lo, lv_hi, lv_bed,
                                    half_width, c_s, c_e, True, mod, cd)
                        inf_l = 0.0
                        num_l = 0.0
                        for j in range(n_s):
                            inf_l += cd[j] * cd[j]
                            num_l += (prof[i, j] - mod[j]) * cd[j]
                        if not inf_l > 0.0:
                            break
                        step = min(max(-num_l / inf_l, -LINE_FIT_GRID_PX), LINE_FIT_GRID_PX)
                        e_ln += step
                        if abs(step) < 1e-3:
                            break
                    _template_at(half_width, e_ln, c_e)
                    _line_model(stat, a, e_ln, s0, nz[i] > 0.0, lv_lo, lv_hi, lv_bed, half_width,
                                c_s, c_e, True, mod, cd)
                    # as a model about the trial edge, linear in the offset, whose
                    # estimate below is the converged one
                    for j in range(n_s):
                        mod[j] += e_ln * cd[j]
                    # an edge on the line itself is not told from it: there the bed
                    # beyond is about as dark as a dark intruder, and what is left, the
                    # blur of the hidden lit background, depends on the blur's shape
                    # (the trial edge too: a fit pulled off the line by the bed's dark top
                    # layer would otherwise escape the test)
                    near_line = (abs(e_ln - s0) < LINE_AMBIGUOUS_PX
                                 or abs(s0) < LINE_AMBIGUOUS_PX)
                else:
                    # what lies behind the intruder does not show through the blur: up
                    # to the trial edge the model takes the level of the first sample
                    # beyond: p_j = a + (B_j - a) o_j
                    # (to first order in the scene's slope along the profile, B'_j: a
                    # scene varying within the blur beyond the edge adds
                    # sigma^2 B'_j o'_j, and the levels inside extrapolate B from the
                    # first sample beyond; not near the bed surface line, a ~1500-count
                    # step that is no slope, and faded in with the rows between the
                    # line and the samples beyond the edge (offsets 1 to K, which give
                    # the slopes), so that a probe moving away from the line changes
                    # smoothly: over LINE_LEVEL_OFFSET_PX past the profile's reach of a
                    # line beyond the edge, and over HIDDEN_LINE_FADE_PX for a line on
                    # the hidden side, which the intruder covers (a bottom just below
                    # it: the bed's top layer beyond is texture like any other)
                    s2 = EDGE_TEMPLATE_SIGMA_PX * EDGE_TEMPLATE_SIGMA_PX
                    fade = 1.0
                    if has_surface:
                        ra = pz + nz[i]
                        rb = pz + half_width * nz[i]
                        gap = max(min(ra, rb) - surface_row, surface_row - max(ra, rb), 0.0)
                        # the line hidden: only its blur reaches the samples
                        f0, f1 = (HIDDEN_LINE_FADE_PX if (surface_row - pz) * nz[i] < 0.0
                                  else (LINE_LEVEL_OFFSET_PX, 2.0 * LINE_LEVEL_OFFSET_PX))
                        fade = min(max((gap - f0) / (f1 - f0), 0.0), 1.0)
                    j1 = half_width + 1
                    sl1 = fade * (stat[j1 + 1] - stat[j1]) if j1 + 1 < n_s else 0.0
                    if not np.isfinite(sl1):
                        sl1 = 0.0
                    for j in range(n_s):
                        oj = float(j - half_width)
                        if j > half_width:
                            if j == j1 or j + 1 >= n_s:
                                slj = (stat[j] - stat[j - 1] if j + 1 >= n_s
                                       else stat[j + 1] - stat[j])
                            else:
                                slj = 0.5 * (stat[j + 1] - stat[j - 1])
                            slj *= fade
                            if not np.isfinite(slj):
                                slj = 0.0
                            cj = stat[j] - a
                            mod[j] = a + cj * tmpl[j] + s2 * slj * dtmpl[j]
                            cd[j] = (cj - slj * oj) * dtmpl[j]
                        else:
                            cj = stat[j1] - a
                            mod[j] = (a + cj * tmpl[j]
                                      + sl1 * (s2 * dtmpl[j] + (oj - 1.0) * tmpl[j]))
                            cd[j] = (cj - sl1) * dtmpl[j]
                info = 0.0
                num = 0.0
                for j in range(n_s):
                    info += cd[j] * cd[j]
                    num += (prof[i, j] - mod[j]) * cd[j]
                if info > 0.0:
                    e_st = -num / info
                    out_f = 0.0
                    out_s = 0.0
                    in_s = 0.0
                    for j in range(ns):
                        out_f += prof[i, n_s - 1 - j]
                        out_s += stat[n_s - 1 - j]
                        in_s += stat[j]
                    out_f /= ns
                    out_s /= ns
                    in_s /= ns
                    # the static scene shows what the frame shows outside the edge, and
                    # something else than the intruder inside it
                    tol = STATIC_MATCH_FRACTION * abs(out_s - a) + STATIC_MATCH_SIGMAS * noise
                    # (unknown inside, NaN: the tracker's own record, which is clean)
                    hidden = not (abs(in_s - a) <= STATIC_MATCH_SIGMAS * noise)
                    # only the bed and a few rows above it are free of the falling intruder
                    # (the surface line's model needs the lit background above it, which
                    # the tracker's record has where it is not NaN)
                    in_bed = line or r_min >= surface_row - STATIC_ABOVE_SURFACE_PX
                    if in_bed and np.isfinite(out_s):
                        cst_static = polarity * (out_s - a)
                    # the model fits the profile to within its (photon) noise
                    # near the line the blur's shape matters across its strong step: the
                    # template is a Gaussian, not the camera's own spread; a model error
                    # of LINE_MODEL_ERROR_FRACTION of the step, within about a pixel of
                    # the line, enters the fit check and the probe's weight
                    fit2 = 0.0
                    var = 0.0
                    a_lvl = max(a - black_level, 1.0)
                    spread = 0.0
                    for j in range(n_s):
                        post = prof[i, j] - mod[j] + e_st * cd[j]
                        fit2 += post * post
                        vj = noise * noise * max(prof[i, j] - black_level, 1.0) / a_lvl
                        if line:
                            mj = (LINE_MODEL_ERROR_FRACTION * abs(lvl_air - lvl_bed)
                                  * math.exp(-0.5 * ((j - half_width - s0)
                                                     / LINE_MODEL_ERROR_WIDTH_PX) ** 2))
                            spread += cd[j] * cd[j] * (1.0 + mj * mj / (noise * noise))
                            vj += mj * mj
                        var += vj
                    use = (abs(out_f - out_s) <= tol and hidden and in_bed and not near_line
                           and fit2 <= STATIC_FIT_SIGMAS ** 2 * var
                           and polarity * (out_s - a) > 0.0 and abs(e_st) <= 1.0
                           and info >= (min_contrast_sigmas * noise) ** 2 * EDGE_TEMPLATE_INFO)
                    if use:
                        e_i = e_st
                        # inverse variance in the units of the others' (noise^2 = 1)
                        w_i = info * info / spread if line else info
            if ok_loc and not use and cst_static < cst:
                # a loaded grain beyond the edge (the frame brighter there than the
                # unloaded scene): its fringes make the outside neither uniform nor the
                # level at the edge, so the extra contrast does not sharpen the
                # estimate; it weighs what the unloaded scene's contrast gives it
                w_i = max(cst_static, 0.0) ** 2 / AREA_ESTIMATE_VARIANCE
                # ... and its ramp across the outer samples biases the estimate
                # (OUTSIDE_RAMP_BIAS; the step's own noise, 2 noise^2, taken out)
                step2 = (prof[i, n_s - 1] - prof[i, n_s - 2]) ** 2 - 2.0 * noise * noise
                if w_i > 0.0 and step2 > 0.0 and noise > 0.0:
                    bias2 = OUTSIDE_RAMP_BIAS * OUTSIDE_RAMP_BIAS * step2 / (cst * cst)
                    w_i = 1.0 / (1.0 / w_i + bias2 / (noise * noise))
            ok[i] = ok_loc or use
            if probe_out:
                out_probe[b, i, 0] = e_i
                out_probe[b, i, 1] = w_i
                out_probe[b, i, 2] = 0.0 if not ok[i] else (1.0 if not use else
                                                              (3.0 if line else 2.0))
            if ok[i]:
                e[i] = e_i
                wgt0[i] = w_i
                scratch[m] = w_i
                m += 1
        # weights relative to the frame's median probe
        wmed = _median_of(scratch, m)
        if not (np.isfinite(wmed) and wmed > 0.0):
            wmed = 1.0
        for i in range(n):
            wgt0[i] = wgt0[i] / wmed if ok[i] else 0.0
            wts[i] = wgt0[i]
        # --- IRLS
        d0 = 0.0
        d1 = 0.0
        d2 = 0.0
        held_th = (hold[b] & HOLD_THETA) != 0
        held_r = (hold[b] & HOLD_DEPTH) != 0
        prior_th = (hold[b] & PRIOR_NO_THETA) == 0
        if has_prior:
            p0 = prior[b, 0] - pose[b, 0]
            p1 = prior[b, 1] - pose[b, 1]
            p2 = (prior[b, 2] - pose[b, 2]) * lever
        scale = np.inf
        tr = 0.0
        for rnd in range(IRLS_ROUNDS + 1):
            a_mat[:, :] = 0.0
            gvec[:] = 0.0
            for i in range(n):
                if wts[i] > 0.0:
                    j0 = nx[i]
                    j1 = nz[i]
                    j2 = (nx[i] * rz[i] - nz[i] * rx[i]) / lever
                    wi = wts[i]
                    a_mat[0, 0] += wi * j0 * j0
                    a_mat[0, 1] += wi * j0 * j1
                    a_mat[0, 2] += wi * j0 * j2
                    a_mat[1, 1] += wi * j1 * j1
                    a_mat[1, 2] += wi * j1 * j2
                    a_mat[2, 2] += wi * j2 * j2
                    gvec[0] += wi * j0 * e[i]
                    gvec[1] += wi * j1 * e[i]
                    gvec[2] += wi * j2 * e[i]
            a_mat[1, 0] = a_mat[0, 1]
            a_mat[2, 0] = a_mat[0, 2]
            a_mat[2, 1] = a_mat[1, 2]
            tr = a_mat[0, 0] + a_mat[1, 1] + a_mat[2, 2]
            # what the probes alone say about the tilt: the Schur complement of the
            # translation block (the tilt's information once u, r are free), and how
            # u, r follow a tilt at fixed edges (-A_uu^-1 A_u theta, per lever px)
            # (the translation held by the prior where the probes leave it open, as in
            # tracking: a flat bottom out of reach must not make the tilt look free)
            t00 = a_mat[0, 0] + PRIOR_WEIGHT
            t11 = a_mat[1, 1] + PRIOR_WEIGHT
            det2 = t00 * t11 - a_mat[0, 1] * a_mat[0, 1]
            if det2 > 0.0:
                sens0 = -(t11 * a_mat[0, 2] - a_mat[0, 1] * a_mat[1, 2]) / det2
                sens1 = -(t00 * a_mat[1, 2] - a_mat[0, 1] * a_mat[0, 2]) / det2
                schur = a_mat[2, 2] + sens0 * a_mat[0, 2] + sens1 * a_mat[1, 2]
            else:
                sens0 = 0.0
                sens1 = 0.0
                schur = 0.0
            # the same for the depth r, given u and theta
            q00 = a_mat[0, 0] + PRIOR_WEIGHT
            q22 = a_mat[2, 2] + PRIOR_WEIGHT
            detq = q00 * q22 - a_mat[0, 2] * a_mat[0, 2]
            schur_r = 0.0
            if detq > 0.0:
                schur_r = a_mat[1, 1] - (q22 * a_mat[0, 1] * a_mat[0, 1]
                                         - 2.0 * a_mat[0, 2] * a_mat[0, 1] * a_mat[1, 2]
                                         + q00 * a_mat[1, 2] * a_mat[1, 2]) / detq
            # held parameters stay where they are: solve for the others only
            for k in range(1, 3):
                if (k == 2 and held_th) or (k == 1 and held_r):
                    for q in range(3):
                        a_mat[k, q] = 0.0
                        a_mat[q, k] = 0.0
                    a_mat[k, k] = 1.0
                    gvec[k] = 0.0
            # a tiny ridge keeps empty frames solvable; poorly fixed directions show
            # up as large standard errors
            ridge = 1e-9 * tr + 1e-12
            for k in range(3):
                a_mat[k, k] += ridge
            if has_prior:
                a_mat[0, 0] += PRIOR_WEIGHT
                gvec[0] += PRIOR_WEIGHT * p0
                if not held_r:
                    a_mat[1, 1] += PRIOR_WEIGHT
                    gvec[1] += PRIOR_WEIGHT * p1
                if not held_th and prior_th:
                    a_mat[2, 2] += PRIOR_WEIGHT
                    gvec[2] += PRIOR_WEIGHT * p2
            _solve3(a_mat, gvec, sol)         # a_mat now holds the inverse
            d0, d1, d2 = sol[0], sol[1], sol[2]
            if held_r:
                d1 = 0.0
            if held_th:
                d2 = 0.0
            m = 0
            for i in range(n):
                j2 = (nx[i] * rz[i] - nz[i] * rx[i]) / lever
                res[i] = e[i] - (nx[i] * d0 + nz[i] * d1 + j2 * d2)
                if ok[i]:
                    scratch[m] = abs(res[i]) * math.sqrt(wgt0[i])
                    m += 1
            if rnd == IRLS_ROUNDS:
                break
            if rnd == 0:
                scale = 1.4826 * _median_of(scratch, m)
                scale = max(scale, MIN_RESIDUAL_SCALE_PX) if np.isfinite(scale) else np.inf
            for i in range(n):
                if ok[i]:
                    z = abs(res[i]) * math.sqrt(wgt0[i]) / scale
                    if z <= REJECT_SIGMAS:
                        wts[i] = wgt0[i] * min(1.0, HUBER_K / max(z, 1e-12))
                    else:
                        wts[i] = 0.0
                else:
                    wts[i] = 0.0
        n_in = 0
        rr = 0.0
        wrr = 0.0
        for i in range(n):
            if wts[i] > 0.0:
                n_in += 1
                rr += res[i] * res[i]
                wrr += wts[i] * res[i] * res[i]
        # covariance of the weighted least squares, s^2 (J'WJ)^-1, s^2 the variance of a
        # unit-weight probe; a direction the probes do not fix gets a huge variance
        cov = a_mat
        n_par = 3 - int(held_th) - int(held_r)
        s2 = wrr / max(n_in - n_par, 1)
        out_rms[b] = math.sqrt(rr / n_in) if n_in > 0 else np.nan
        out_sigma[b, 0] = math.sqrt(abs(cov[0, 0]) * s2)
        out_sigma[b, 1] = 0.0 if held_r else math.sqrt(abs(cov[1, 1]) * s2)
        out_sigma[b, 2] = 0.0 if held_th else math.sqrt(abs(cov[2, 2]) * s2) / lever
        out_free[b, 0] = math.sqrt(s2 / schur) / lever if schur > 0.0 else np.inf
        out_free[b, 1] = math.sqrt(s2 / schur_r) if schur_r > 0.0 else np.inf
        out_sens[b, 0] = sens0 * lever
        out_sens[b, 1] = sens1 * lever
        out_nin[b] = n_in
        out_nvis[b] = n_vis
        good = (tr > 0.0 and n_in >= min_probes and n_in >= min_inlier_fraction * n_vis
                and np.isfinite(d0) and np.isfinite(d1) and np.isfinite(d2))
        out_ok[b] = good
        out_delta[b, 0] = d0 if good else 0.0
        out_delta[b, 1] = d1 if good else 0.0
        out_delta[b, 2] = d2 / lever if good else 0.0
        if carry and good:
            slot = n_corr % CARRY_FRAMES
            for q in range(3):
                corr[slot, q] = out_carry[b, q] + out_delta[b, q]
            n_corr += 1


@dataclass
class _Step:
    delta: np.ndarray        # (B, 3) du, dr, dtheta [px, px, rad]
    sigma: np.ndarray        # (B, 3) standard errors (0 where held)
    rms: np.ndarray          # (B,) RMS residual of the inliers [px]
    n_inliers: np.ndarray    # (B,)
    n_inframe: np.ndarray    # (B,) probes whose profile lies in the frame
    ok: np.ndarray           # (B,) a well-determined solution
    free_sigma: np.ndarray   # (B, 2) standard errors of theta [rad] and r [px] from the
                             # probes alone (the other parameters free)
    sens: np.ndarray         # (B, 2) du, dr that follow a tilt at fixed edges [px/rad]
    held: np.ndarray         # (B,) flags of the held parameters (HOLD_THETA, HOLD_DEPTH)
    carry: np.ndarray        # (B, 3) what the step started from beyond the given pose
                             # (``delta`` includes it; the step itself is delta - carry)
    step_px: np.ndarray | None = None   # (B,) size of the last step [px] (refine)


#: Frame dtypes the compiled kernels take as they are (others are converted to float32).
_KERNEL_DTYPES = (np.uint8, np.uint16, np.int16, np.float32, np.float64)


def _kernel_frames(frames: np.ndarray) -> np.ndarray:
    """The frames as the compiled kernels take them: a C-contiguous read-only view.

    One array type per dtype, whatever the caller holds (a writable array, a read-only
    memory map, a strided window: those are copied), so that each kernel is compiled
    for one signature per frame dtype rather than one per layout and flag (each
    specialisation of ``_step_kernel`` costs ~12 s to compile on a fresh install).
    """
    frames = np.asarray(frames)
    return _read_only(frames, None if frames.dtype in _KERNEL_DTYPES else np.float32)


class _Fitter:
    """Outline-to-edge fit of a batch of frames (numpy, vectorised over frames)."""

    def __init__(self, probes: OutlineProbes, polarity: float, frame_shape: tuple[int, int],
                 params: dict, static: np.ndarray | None = None,
                 surface_row: float | None = None, black_level: float = 0.0):
        self.probes = probes
        self.polarity = polarity
        self.h, self.w = frame_shape
        self.p = params
        self.lever = probes.half_width_px
        self.static = None
        self.surface_row = None if surface_row is None else float(surface_row)
        self.black_level = float(black_level)
        if (static is not None and surface_row is not None
                and np.shape(static) == tuple(frame_shape)):
            self.static = np.ascontiguousarray(static, dtype=np.float32)
        k = params["fine_half_width_px"]
        j = np.arange(-k, k + 1, dtype=np.float64)
        # edge template: a step blurred by the pixel and the optics, as a Gaussian
        sig = EDGE_TEMPLATE_SIGMA_PX
        self._tmpl = 0.5 * (1.0 + erf(j / (math.sqrt(2.0) * sig)))
        self._dtmpl = np.exp(-0.5 * (j / sig) ** 2) / (math.sqrt(2 * math.pi) * sig)
        self._static_arr = self.static if self.static is not None else np.zeros((2, 2), np.float32)
        self._pts = np.ascontiguousarray(probes.points, dtype=np.float64)
        # the outline's extremes in any orientation are those of its convex hull
        hull = cv2.convexHull(np.asarray(probes.vertices, np.float32), returnPoints=False)
        self._hull = np.asarray(probes.vertices, np.float64)[np.sort(hull.ravel())]
        self._nrm = np.ascontiguousarray(probes.normals, dtype=np.float64)

    def set_static(self, static: np.ndarray) -> None:
        """Replace the static scene (NaN where unknown)."""
        if self.surface_row is None or np.shape(static) != (self.h, self.w):
            return
        self.static = np.ascontiguousarray(static, dtype=np.float32)
        self._static_arr = self.static

    def step(self, frames: np.ndarray, pose: np.ndarray, half_width: int, area: bool,
             prior: np.ndarray | None = None, idx: np.ndarray | None = None,
             hold: np.ndarray | None = None, probe_out: np.ndarray | None = None,
             carry: bool = False) -> _Step:
        """One sampling of the frames at ``pose`` (B, 3) and the robust solve.

        Per probe: the profile along its normal (bilinear samples at whole-pixel
        offsets ``-K..K``); the inside and outside levels from the two samples at each
        end; the edge offset (``area``: the area estimate checked against the 50 %
        crossing; else the 50 % crossing nearest to the trial point); with a static
        scene, in the bed and just above it, the template fit against it (``p_j = a +
        (B_j - a) o(j - e)``), used where it matches the frame outside the edge, shows
        something else than the intruder inside, and fits the profile within the
        noise. Probes with too little contrast for the image noise are dropped, and
        so are the two-level estimates of probes whose profile straddles the bed
        surface line (their static-scene estimate, which models the line, stays).
        Then the weighted (inverse variance: ``info`` for the template fit,
        ``contrast^2 / 5.25`` for the area estimate), Huber-reweighted least squares
        for the rigid motion.

        ``prior`` (B, 3), the prediction from the previous frames, enters as a weak
        prior (``PRIOR_WEIGHT``): it holds the directions that the visible probes do
        not fix (e.g. the depth of a flat-bottomed intruder while only its vertical
        walls are measured) and is negligible in the others. ``idx`` picks the frames
        of ``frames`` that the poses belong to (default: all, in order). Where
        ``hold`` (B,) is true the tilt stays at ``pose[:, 2]`` and only u, r are
        fitted (a circular arc alone does not fix the rotation about its centre);
        likewise the depth r where it has ``HOLD_DEPTH``. With ``carry`` the frames are
        consecutive frames predicted together, and each starts from its pose plus the
        mean correction the last ``CARRY_FRAMES`` frames before it needed
        (``_Step.carry``).
        """
        bsz = len(pose)
        idx = np.ascontiguousarray(np.arange(bsz) if idx is None else idx, dtype=np.int64)
        frames = _kernel_frames(frames)
        delta = np.zeros((bsz, 3))
        sigma = np.zeros((bsz, 3))
        free = np.zeros((bsz, 2))
        sens = np.zeros((bsz, 2))
        rms = np.zeros(bsz)
        n_in = np.zeros(bsz, np.int64)
        n_vis = np.zeros(bsz, np.int64)
        ok = np.zeros(bsz, bool)
        out_carry = np.zeros((bsz, 3))
        has_prior = prior is not None
        hold = (np.zeros(bsz, np.int64) if hold is None
                else np.ascontiguousarray(hold, dtype=np.int64))
        _step_kernel(frames, idx, self._static_arr, self.static is not None,
                     np.array(pose, dtype=np.float64, order="C"),
                     np.ascontiguousarray(prior if has_prior else pose, dtype=np.float64),
                     has_prior, hold, self._pts, self._nrm, float(self.lever),
                     int(half_width), bool(area), float(self.polarity),
                     float(self.surface_row if self.surface_row is not None else 0.0),
                     self.surface_row is not None, self.black_level, self._tmpl, self._dtmpl,
                     float(self.p["min_contrast_sigmas"]), float(self.p["min_probes"]),
                     float(self.p["min_inlier_fraction"]),
                     delta, sigma, free, sens, rms, n_in, n_vis, ok,
                     np.zeros((0, 0, 3)) if probe_out is None else probe_out,
                     bool(carry), out_carry, quantization_noise(frames.dtype))
        return _Step(delta=delta + out_carry, sigma=sigma, rms=rms, n_inliers=n_in,
                     n_inframe=n_vis, ok=ok, free_sigma=free, sens=sens, held=hold.copy(),
                     carry=out_carry)

    def _step_px(self, st: _Step) -> np.ndarray:
        d = st.delta - st.carry
        return np.maximum(np.abs(d[:, :2]).max(axis=1), np.abs(d[:, 2]) * self.lever)

    def _iterate(self, frames, pose, schedule, pri, hold, idx, carry=False) -> _Step:
        """Steps of ``schedule`` on the frames ``idx`` (poses updated in place), then up
        to ``EXTRA_ITERATIONS`` more fine steps for those whose last step was large.

        The extra steps are damped where they reverse (each reversal halves the
        frame's gain): probes that switch between estimates as the trial pose moves
        (an edge at the bed surface line) can make the plain iteration cycle; damped,
        it settles between the states, and half the last undamped step is added to
        the pose's standard errors. With ``carry`` (consecutive frames from one
        prediction) the first step starts each frame from the correction the frames
        before it needed (:meth:`step`).
        """
        last = None
        for k, (half_width, area) in enumerate(schedule):
            last = self.step(frames, pose[idx], half_width, area,
                             None if pri is None else pri[idx], idx=idx, hold=hold[idx],
                             carry=carry and k == 0)
            pose[idx] += last.delta
            if k + 1 < len(schedule):
                last.carry[:] = 0.0   # (the step's size is the last one's)
        half_width, area = schedule[-1]
        gain = np.ones(len(idx))
        raw = last.delta - last.carry
        scale = np.array([1.0, 1.0, self.lever])
        for _ in range(EXTRA_ITERATIONS):
            redo = np.flatnonzero(last.ok & (self._step_px(last) > SETTLED_STEP_PX))
            if len(redo) == 0:
                break
            sel = idx[redo]
            st = self.step(frames, pose[sel], half_width, area,
                           None if pri is None else pri[sel], idx=sel, hold=hold[sel])
            back = np.einsum("ij,ij->i", st.delta * scale, raw[redo] * scale) < 0.0
            gain[redo[back]] *= 0.5
            raw[redo] = st.delta
            st.delta = st.delta * gain[redo][:, None]
            pose[sel] += st.delta
            for f in fields(_Step):
                if f.name != "step_px":
                    getattr(last, f.name)[redo] = getattr(st, f.name)
        damped = gain < 1.0
        if damped.any():
            last.sigma[damped] = np.hypot(last.sigma[damped], 0.5 * np.abs(raw[damped]))
            last.sigma[damped & ((last.held & HOLD_DEPTH) != 0), 1] = 0.0
            last.sigma[damped & ((last.held & HOLD_THETA) != 0), 2] = 0.0
        last.step_px = self._step_px(last)
        return last

    def refine(self, frames: np.ndarray, pose0: np.ndarray, schedule: list[tuple[int, bool]],
               prior: bool = False, depth_gap: np.ndarray | None = None, depth_sigma=None,
               theta_prior: bool = True, carry: bool = False
               ) -> tuple[np.ndarray, _Step, np.ndarray]:
        """Iterate :meth:`step` over ``schedule`` (half width, area?) and report convergence.

        With ``prior``, ``pose0`` (a prediction) is the prior of every step. A parameter
        that the probes alone leave open is then held and the others fitted again: the
        tilt where its standard error exceeds ``max_theta_sigma_rad`` (e.g. a circular
        nose whose tail is out of view; held at the prediction's, or without a prior
        at ``THETA_HOLD_DEFAULT_RAD``), the depth where its exceeds
        ``max_pose_sigma_px``, or exceeds ``DEPTH_HOLD_MIN_SIGMA_PX`` and
        ``DEPTH_HOLD_RATIO`` times the prediction's own uncertainty (a flat bottom on
        or just below the bed surface line; held at the prediction's, only with a
        prior): ``depth_sigma(h)`` [px] for a prediction ``h`` frames past the last
        measured depth, ``depth_gap`` (B,) that ``h`` for each frame. Without
        ``theta_prior`` the prediction's tilt (itself held) is no prior of the fit.
        :meth:`precise` counts held parameters as fixed; :meth:`PoseTracker._store`
        reports them with their stated uncertainty.
        """
        pose = pose0.astype(np.float64).copy()
        pri = pose0.astype(np.float64) if prior else None
        bsz = len(pose)
        all_idx = np.arange(bsz)
        hold = np.full(bsz, 0 if theta_prior else PRIOR_NO_THETA, np.int64)
        last = self._iterate(frames, pose, schedule, pri, hold, all_idx, carry=carry)
        if self.p["hold_theta"]:
            hold[last.ok & (last.free_sigma[:, 0] > self.p["max_theta_sigma_rad"])] |= HOLD_THETA
        if prior and self.p["hold_depth"]:
            lim = np.full(bsz, float(self.p["max_pose_sigma_px"]))
            if depth_gap is not None and depth_sigma is not None:
                lim = np.minimum(lim, np.maximum(DEPTH_HOLD_RATIO * depth_sigma(depth_gap),
                                                 DEPTH_HOLD_MIN_SIGMA_PX))
            hold[last.ok & (last.free_sigma[:, 1] > lim)] |= HOLD_DEPTH
        need = np.flatnonzero(hold & (HOLD_THETA | HOLD_DEPTH))
        if len(need):
            th = (hold[need] & HOLD_THETA) != 0
            theta = pri[need, 2] if prior else np.full(len(need), THETA_HOLD_DEFAULT_RAD)
            theta = np.where(th, theta, pose[need, 2])
            # move along the direction the probes leave open: tilt to the held value,
            # translation as the edges require
            pose[need, :2] += last.sens[need] * (theta - pose[need, 2])[:, None]
            pose[need, 2] = theta
            dep = need[(hold[need] & HOLD_DEPTH) != 0]   # (only with a prior)
            if len(dep):
                pose[dep, 1] = pri[dep, 1]
            sched = [(self.p["capture_half_width_px"], False)] + \
                [sc for sc in schedule if sc[1]]
            st = self._iterate(frames, pose, sched, pri, hold, need)
            for f in fields(_Step):
                getattr(last, f.name)[need] = getattr(st, f.name)
        tol = self.p["converged_step_px"]
        if prior:  # the prior bounds what the probes leave open
            return pose, last, last.ok & (last.step_px <= TRACK_STEP_PX)
        good = (last.ok & (last.step_px <= tol)
                & np.all(last.sigma[:, :2] <= MAX_TRACK_SIGMA_PX, axis=1)
                & (((last.held & HOLD_THETA) != 0)
                   | (last.sigma[:, 2] * self.lever <= MAX_TRACK_SIGMA_PX)))
        return pose, last, good

    def precise(self, st: _Step) -> np.ndarray:
        """Frames whose pose is fixed well enough to be reported (held parameters count
        as fixed: their stated uncertainty is reported instead)."""
        settled = np.ones(len(st.sigma), bool) if st.step_px is None else \
            st.step_px <= self.p["converged_step_px"]
        return (settled & np.all(st.sigma[:, :2] <= self.p["max_pose_sigma_px"], axis=1)
                & (((st.held & HOLD_THETA) != 0)
                   | (st.sigma[:, 2] <= self.p["max_theta_sigma_rad"])))

    def partly_out(self, pose: np.ndarray) -> np.ndarray:
        """True where part of the outline polygon lies outside the frame."""
        pose = np.ascontiguousarray(pose, dtype=np.float64)
        out = np.empty(len(pose), bool)
        _hull_outside(self._hull, np.cos(pose[:, 2]), np.sin(pose[:, 2]), pose,
                      float(self.w), float(self.h), out)
        return out


@njit(cache=True, nogil=True)
def _hull_outside(hull, cos_t, sin_t, pose, w, h, out):  # pragma: no cover - compiled
    """Per frame, whether a hull vertex at the pose ``pose[k]`` (tilt's cosine and sine
    given) lies outside the frame's pixel centres' box grown by half a pixel.

    :func:`_rotate`'s map, operation for operation (the same vertex coordinates as
    numpy's), one frame at a time instead of ~20 numpy calls over the batch (~0.13
    ms a batch of the tracker's bookkeeping)."""
    for k in range(pose.shape[0]):
        c = cos_t[k]
        s = sin_t[k]
        hit = False
        for i in range(hull.shape[0]):
            x = hull[i, 0]
            z = hull[i, 1]
            vu = (x * c + z * s) + pose[k, 0]
            vr = (-x * s + z * c) + pose[k, 1]
            if vu < -0.5 or vu > w - 0.5 or vr < -0.5 or vr > h - 0.5:
                hit = True
                break
        out[k] = hit


# ---------------------------------------------------------------------------
# coarse detection


@njit(cache=True, nogil=True)
def _icp_place(body, body_nrm, pose, h, w, pts, nrm, rel):
    """The dense outline at ``pose`` (as :func:`_rotate`); returns the in-frame mask."""
    c = math.cos(pose[2])
    s = math.sin(pose[2])
    inside = np.empty(body.shape[0], np.bool_)
    for i in range(body.shape[0]):
        x, z = body[i, 0], body[i, 1]
        rel[i, 0] = x * c + z * s
        rel[i, 1] = -x * s + z * c
        x, z = body_nrm[i, 0], body_nrm[i, 1]
        nrm[i, 0] = x * c + z * s
        nrm[i, 1] = -x * s + z * c
        pts[i, 0] = rel[i, 0] + pose[0]
        pts[i, 1] = rel[i, 1] + pose[1]
        inside[i] = (pts[i, 0] >= 1) and (pts[i, 0] <= w - 2) and (pts[i, 1] >= 1) \
            and (pts[i, 1] <= h - 2)
    return inside


@njit(cache=True, nogil=True, inline="always")
def _icp_residual(contour, pts, nrm, k, i):
    """Distance along probe ``i``'s normal from it to its matched contour point ``k``."""
    return (contour[k, 0] - pts[i, 0]) * nrm[i, 0] + (contour[k, 1] - pts[i, 1]) * nrm[i, 1]


@njit(cache=True, nogil=True)
def _icp_solve(contour, pts, nrm, rel, sel, idx, dist, reach, delta):
    """One point-to-line step from the matches within ``reach``: the 3 x 3 normal
    equations of the rigid motion, solved into ``delta``; returns the matches and the
    RMS residual after the step (NaN, and ``delta`` not to be used, when the equations
    are singular or there are fewer than 10 matches)."""
    a = np.zeros((3, 3))
    g = np.zeros(3)
    n_m = 0
    for q in range(sel.shape[0]):
        if dist[q] > reach:
            continue
        i = sel[q]
        e = _icp_residual(contour, pts, nrm, idx[q], i)
        j = (nrm[i, 0], nrm[i, 1], nrm[i, 0] * rel[i, 1] - nrm[i, 1] * rel[i, 0])
        for u in range(3):
            g[u] += j[u] * e
            for v in range(3):
                a[u, v] += j[u] * j[v]
        n_m += 1
    if n_m < 10:
        return n_m, np.nan
    scale = a[0, 0] + a[1, 1] + a[2, 2]
    det = _solve3(a, g, delta)
    if not abs(det) > 1e-12 * scale ** 3:
        return n_m, np.nan
    rr = 0.0
    for q in range(sel.shape[0]):
        if dist[q] > reach:
            continue
        i = sel[q]
        e = _icp_residual(contour, pts, nrm, idx[q], i)
        f = (nrm[i, 0] * delta[0] + nrm[i, 1] * delta[1]
             + (nrm[i, 0] * rel[i, 1] - nrm[i, 1] * rel[i, 0]) * delta[2])
        rr += (e - f) ** 2
    return n_m, math.sqrt(rr / n_m)


def _icp(contour: np.ndarray, probes: OutlineProbes, pose: np.ndarray, shape: tuple[int, int],
         max_dist0: float) -> tuple[np.ndarray, float, float]:
    """Point-to-line ICP of the dense outline onto blob contour points (u, r).

    Returns the pose, the RMS distance of the matched outline points [px] and the
    fraction of matches: in-frame outline points that found a contour point within
    reach, times contour points that found an outline point (both must be explained:
    a blob that merged with something else, or a pose that explains only part of the
    blob, scores low). The placing and the normal equations of each step are
    compiled (``_icp_place``, ``_icp_solve``); numpy's dozen small array operations
    per step made the search ~100 us a step.
    """
    tree = cKDTree(contour)
    h, w = shape
    pose = pose.astype(float).copy()
    rms, frac = np.inf, 0.0
    body, body_nrm = probes.dense_points, probes.dense_normals
    pts, nrm, rel = np.empty_like(body), np.empty_like(body), np.empty_like(body)
    delta = np.zeros(3)
    contour = np.ascontiguousarray(contour, dtype=np.float64)
    for it in range(ICP_ITERATIONS):
        inside = _icp_place(body, body_nrm, pose, h, w, pts, nrm, rel)
        sel = np.flatnonzero(inside)
        if len(sel) < 10:
            return pose, np.inf, 0.0
        reach = max(max_dist0 * (1.0 - it / ICP_ITERATIONS), 3.0)
        # only matches within reach count: the tree need not look further (the same
        # matches; those beyond come back at infinity, index len(contour), unused)
        dist, idx = tree.query(pts[sel], distance_upper_bound=reach * ICP_BOUND_FACTOR)
        n_m, step_rms = _icp_solve(contour, pts, nrm, rel, sel, idx, dist, reach, delta)
        frac = n_m / len(sel)
        if n_m < 10:
            return pose, np.inf, frac
        if not np.isfinite(step_rms):
            # a direction the matches leave open (a straight edge alone): least squares'
            # minimum-norm step, as numpy gives it
            m = dist <= reach
            i = sel[m]
            p, n, r_ = pts[i], nrm[i], rel[i]
            e = np.einsum("ij,ij->i", contour[idx[m]] - p, n)
            jac = np.stack([n[:, 0], n[:, 1], n[:, 0] * r_[:, 1] - n[:, 1] * r_[:, 0]], axis=1)
            delta, *_ = np.linalg.lstsq(jac, e, rcond=None)
            step_rms = float(np.sqrt(np.mean((e - jac @ delta) ** 2)))
        pose += delta
        rms = float(step_rms)
        if np.abs(delta[:2]).max() < 0.05 and abs(delta[2]) * probes.half_width_px < 0.05:
            break
    inside = _icp_place(body, body_nrm, pose, h, w, pts, nrm, rel)
    if inside.sum() < 10:
        return pose, np.inf, 0.0
    near = max(3.0, 0.5 * max_dist0)
    back, _ = cKDTree(pts[inside]).query(contour, distance_upper_bound=near * ICP_BOUND_FACTOR)
    frac *= float(np.mean(back <= near))
    return pose, rms, frac


def _blob_candidates(blob: np.ndarray, f: int, probes: OutlineProbes,
                     shape: tuple[int, int]) -> list[tuple[float, np.ndarray]]:
    """Candidate poses for one blob of a downsampled frame: ICP from its bounding box."""
    h, w = shape
    hs, ws = blob.shape
    contours, _ = cv2.findContours(blob, cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_NONE)
    if not contours:
        return []
    cont = max(contours, key=len)[:, 0, :].astype(float)
    # drop the contour where it runs along the frame border (the outline continues outside)
    on_border = ((cont[:, 0] <= 0) | (cont[:, 0] >= ws - 1) | (cont[:, 1] <= 0)
                 | (cont[:, 1] >= hs - 1))
    cont = (cont[~on_border] + 0.5) * f - 0.5
    if len(cont) < 10:
        return []
    ys, xs = np.nonzero(blob)
    x0, x1, y0, y1 = xs.min(), xs.max() + 1, ys.min(), ys.max() + 1
    u0, u1, r0, r1 = x0 * f - 0.5, x1 * f - 0.5, y0 * f - 0.5, y1 * f - 0.5
    t_left, t_right, t_top, t_bottom = x0 <= 0, x1 >= ws, y0 <= 0, y1 >= hs
    cu, cr = (xs.mean() + 0.5) * f - 0.5, (ys.mean() + 0.5) * f - 0.5
    out = []
    for theta0 in DETECT_THETAS_RAD:
        v = _rotate(probes.vertices, np.array([theta0]))[0]
        xmin, xmax = v[:, 0].min(), v[:, 0].max()
        zmin, zmax = v[:, 1].min(), v[:, 1].max()
        # place the outline's extent on the sides of the blob that are not cut by the border
        if t_left == t_right:
            u = cu if t_left else 0.5 * (u0 - xmin + u1 - xmax)
        else:
            u = u1 - xmax if t_left else u0 - xmin
        if t_top == t_bottom:
            r = cr if t_top else 0.5 * (r0 - zmin + r1 - zmax)
        else:
            r = r1 - zmax if t_top else r0 - zmin
        pose, rms, frac = _icp(cont, probes, np.array([u, r, theta0]), (h, w), 4.0 * f)
        if np.isfinite(rms):
            out.append((rms / max(frac, 1e-3), pose))
        if np.isfinite(rms) and rms < 0.75 * f and frac > 0.8:
            break
    return out


def _uniform(frame: np.ndarray, blob: np.ndarray, f: int) -> bool:
    """True when the frame is smooth inside a blob, as on the intruder (noise only) and
    unlike a dim patch of grains and gaps.

    The roughness is the ``DETECT_SMOOTH_QUANTILE`` quantile of the differences between
    horizontal neighbours inside the (eroded) blob, relative to its median level in
    the raw frame (camera counts, black level included). A
    blob below ``DETECT_MAX_ROUGHNESS`` is smooth; a rougher one (a very dark intruder
    in a noisy camera) still passes when its differences do not grow with distance
    (those 3 px apart at most ``DETECT_NOISE_LIKE_RATIO`` times those 1 px apart):
    white noise, not the blurred texture of grains.
    """
    inner = cv2.erode(blob, np.ones((3, 3), np.uint8))
    ys, xs = np.nonzero(inner)
    if len(ys) < DETECT_MIN_SMOOTH_SAMPLES:
        return False
    img = frame
    # full-resolution pixels at the centres of the blob's cells
    r = np.clip(ys * f + f // 2, 0, img.shape[0] - 1)
    c = np.clip(xs * f + f // 2, 0, img.shape[1] - 2)
    a, b = img[r, c].astype(np.float32), img[r, c + 1].astype(np.float32)
    level = float(np.median(np.abs(a)))
    if level <= 0:
        return False
    rough = float(np.quantile(np.abs(a - b), DETECT_SMOOTH_QUANTILE))
    if rough <= DETECT_MAX_ROUGHNESS * level:
        return True
    c3 = np.clip(c, 0, img.shape[1] - 4)
    rough3 = float(np.quantile(np.abs(img[r, c3].astype(np.float32) - img[r, c3 + 3]),
                               DETECT_SMOOTH_QUANTILE))
    return (rough <= DETECT_MAX_NOISE_ROUGHNESS * level
            and rough3 <= DETECT_NOISE_LIKE_RATIO * rough)


def detect_pose(frame: np.ndarray, probes: OutlineProbes, appearance: str, *,
                area_px: float, background=None,
                min_visible_fraction: float = DEFAULT_MIN_VISIBLE_FRACTION
                ) -> list[np.ndarray]:
    """Coarse candidate poses of the intruder in one frame (initial guesses only).

    The frame (flattened by the background's black level and illumination when one
    is given) is downsampled so the intruder is about ``DETECT_WIDTH_PX`` wide, which
    averages the grain texture away. Pixels darker (brighter, for a bright intruder)
    than thresholds at ``DETECT_THRESHOLD_FRACTIONS`` of the way from the frame's
    extreme level to its typical level form blobs; each blob of a plausible area is
    matched to the outline by point-to-line ICP from its bounding box.

    Parameters
    ----------
    frame : ndarray, shape (H, W)
    probes : OutlineProbes
    appearance : {"dark", "bright"}
    area_px : float
        Area of the intruder [px^2].
    background : Background, optional
        Its ``illumination`` (and ``black_level``) are divided out first.
    min_visible_fraction : float
        Least blob area as a fraction of ``area_px``.

    Returns
    -------
    list of ndarray
        Candidate poses (u, r, theta), most plausible first; empty when no blob fits.
    """
    h, w = frame.shape
    img = frame.astype(np.float32)
    illum = getattr(background, "illumination", None)
    if illum is not None:
        img = (img - float(getattr(background, "black_level", 0.0))) / illum
    f = max(1, int(round(2.0 * probes.half_width_px / DETECT_WIDTH_PX)))
    hs, ws = max(1, h // f), max(1, w // f)
    small = cv2.resize(img[: hs * f, : ws * f], (ws, hs), interpolation=cv2.INTER_AREA)
    if appearance == "dark":
        ext, typ = np.percentile(small, [0.5, 75.0])
    else:
        ext, typ = np.percentile(small, [99.5, 25.0])
    min_area = min_visible_fraction * area_px / (f * f)
    max_area = DETECT_MAX_AREA_FACTOR * area_px / (f * f)
    cands: list[tuple[float, np.ndarray]] = []
    for frac in DETECT_THRESHOLD_FRACTIONS:
        t = ext + frac * (typ - ext)
        mask = (small < t) if appearance == "dark" else (small > t)
        n_lab, labels, stats, _ = cv2.connectedComponentsWithStats(mask.astype(np.uint8), 4)
        areas = stats[1:, cv2.CC_STAT_AREA]
        for lab in 1 + np.argsort(-areas)[:DETECT_BLOBS_PER_THRESHOLD]:
            if not (min_area <= stats[lab, cv2.CC_STAT_AREA] <= max_area):
                continue
            blob = (labels == lab).astype(np.uint8)
            if not _uniform(frame, blob, f):
                continue
            cands.extend(_blob_candidates(blob, f, probes, (h, w)))
    cands.sort(key=lambda c: c[0])
    out: list[np.ndarray] = []
    for score, pose in cands:  # drop near-duplicates
        if all(np.hypot(*(pose[:2] - o[:2])) > f or abs(pose[2] - o[2]) > 0.05 for o in out):
            out.append(pose)
    return out


# ---------------------------------------------------------------------------
# tracking


_PARAM_DEFAULTS = dict(
    point_spacing_px=None,
    corner_margin_px=DEFAULT_CORNER_MARGIN_PX,
    fine_half_width_px=FINE_HALF_WIDTH_PX,
    capture_half_width_px=CAPTURE_HALF_WIDTH_PX,
    fine_iterations=FINE_ITERATIONS,
    min_contrast_sigmas=MIN_CONTRAST_SIGMAS,
    min_probes=MIN_PROBES,
    min_inlier_fraction=MIN_INLIER_FRACTION,
    max_pose_sigma_px=MAX_POSE_SIGMA_PX,
    max_theta_sigma_rad=MAX_THETA_SIGMA_RAD,
    converged_step_px=CONVERGED_STEP_PX,
    batch_frames=DEFAULT_BATCH_FRAMES,
    max_accel_m_s2=DEFAULT_MAX_ACCEL_M_S2,
    fps=None,
    min_visible_fraction=DEFAULT_MIN_VISIBLE_FRACTION,
    surface_row=None,
    hold_theta=True,
    hold_depth=True,
    record_scene=True,
)


class _SceneRecord:
    """The scene around the bed surface as the tracker sees it, without the intruder.

    The background's static scene is the median of opening frames; when those run past
    the impact (a recording that starts shortly before it), the pixels the intruder
    covered in most of them, just above and below the surface, show the intruder, and
    the static model of the edge profiles cannot be used exactly where the flat bottom
    of a nose meets the surface line. Every frame tracked before contact shows those
    pixels uncovered wherever the outline is not (the unloaded bed and the lit
    background above it), so their mean over such frames, with the pixels within
    ``SCENE_MASK_MARGIN_PX`` of the tracked outline left out, is the scene behind the
    intruder there. Rows from ``SCENE_ABOVE_SURFACE_PX`` (plus a profile's reach)
    above the surface to ``SCENE_BELOW_SURFACE_WIDTHS`` intruder widths below it are
    recorded; recording stops at the first frame whose lowest point comes within
    ``SCENE_CONTACT_GUARD_PX`` of the surface.
    """

    def __init__(self, shape: tuple[int, int], surface_row: float, vertices: np.ndarray,
                 base: np.ndarray | None, reach_px: int, below_px: float):
        self.h, self.w = shape
        self.surface_row = float(surface_row)
        self.row0 = int(np.clip(math.floor(surface_row - SCENE_ABOVE_SURFACE_PX) - reach_px - 1,
                                0, self.h))
        self.row1 = int(np.clip(math.ceil(surface_row + below_px), self.row0, self.h))
        nb = self.row1 - self.row0
        self.sum = np.zeros((nb, self.w))
        self.masked = np.zeros((nb, self.w), np.int32)  # frames not recorded (near it)
        self.covered = np.zeros((nb, self.w), bool)   # under the intruder while recording
        self.vertices = vertices
        self.static = (np.full(shape, np.nan, np.float32) if base is None
                       else np.array(base, dtype=np.float32))
        self._base_band = self.static[self.row0:self.row1].copy()
        self.frozen = nb == 0
        self.n_frames = 0
        m = 2 * SCENE_MASK_MARGIN_PX + 1
        self._kernel = cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (m, m))

    def add(self, frames: np.ndarray, poses: np.ndarray, use: np.ndarray) -> bool:
        """Record the frames (n, H, W) at their poses (n, 3) where ``use``; returns
        whether the record changed."""
        if self.frozen:
            return False
        added = False
        m = SCENE_MASK_MARGIN_PX
        for frame, pose, u in zip(frames, poses, use):
            if not (u and np.all(np.isfinite(pose))):
                continue
            v = _rotate(self.vertices, pose[2:3])[0] + pose[:2]
            if v[:, 1].max() >= self.surface_row - SCENE_CONTACT_GUARD_PX:
                self.frozen = True
                break
            # every pixel of the band is added, and those near the outline (a small box)
            # taken out again: no per-pixel selection over the whole band
            self.sum += frame[self.row0:self.row1]
            self.n_frames += 1
            added = True
            v_b = v - (0.0, self.row0)
            r0 = max(int(math.floor(v_b[:, 1].min())) - m - 1, 0)
            r1 = min(int(math.ceil(v_b[:, 1].max())) + m + 2, self.row1 - self.row0)
            c0 = max(int(math.floor(v_b[:, 0].min())) - m - 1, 0)
            c1 = min(int(math.ceil(v_b[:, 0].max())) + m + 2, self.w)
            if r1 <= r0 or c1 <= c0:
                continue
            mask = np.zeros((r1 - r0, c1 - c0), np.uint8)
            pts = np.round((v_b - (c0, r0)) * 16.0).astype(np.int32)
            cv2.fillPoly(mask, [pts], 1, lineType=cv2.LINE_8, shift=4)
            self.covered[r0:r1, c0:c1] |= mask.astype(bool)
            near = cv2.dilate(mask, self._kernel)
            self.sum[r0:r1, c0:c1] -= near * frame[self.row0 + r0:self.row0 + r1, c0:c1]
            self.masked[r0:r1, c0:c1] += near
        if added:
            # recorded pixels; the background's where the intruder never covered them
            # while recording (it may show the intruder where it did); else unknown
            count = self.n_frames - self.masked
            known = count >= MIN_SCENE_FRAMES
            band = np.where(self.covered, np.float32(np.nan), self._base_band)
            band[known] = (self.sum[known] / count[known]).astype(np.float32)
            self.static[self.row0:self.row1] = band
        return added


class PoseTracker:
    """Streaming pose tracker: feed it consecutive chunks of frames.

    Parameters
    ----------
    geom : IntruderGeometry
        The intruder.
    m_per_px : float
        Scale [m/px].
    appearance : {"dark", "bright"}
        The intruder's contrast against bed and background (scene).
    background : Background, optional
        The recording's :class:`photoimpact.stages.flatten.Background` (from the
        pre-impact frames). Its static scene models the edge profiles in the bed
        (module docstring, step 3), its ``surface_row`` marks the bed surface and its
        illumination flattens the frame for the coarse detection. Without it every
        profile is normalised by its own two levels: fine above the bed and for
        pointed noses, but a flat bottom in the bed's texture is then measured far
        worse (``benchmarks/bench_pose.py``): give it whenever there are pre-impact
        frames.
    **params
        Overrides of the module's defaults: ``point_spacing_px``, ``corner_margin_px``,
        ``fine_half_width_px``, ``capture_half_width_px``, ``fine_iterations``,
        ``min_contrast_sigmas``, ``min_probes``, ``min_inlier_fraction``,
        ``max_pose_sigma_px``, ``max_theta_sigma_rad``, ``converged_step_px``, ``batch_frames``,
        ``max_accel_m_s2``, ``fps`` (frame rate, sizes the batches with
        ``max_accel_m_s2``; without it batches grow only with the tracked history),
        ``min_visible_fraction``, ``surface_row`` (the bed surface row; default the
        background's: the surface line is modelled near the edges, and the scene
        around it recorded), ``hold_theta`` and ``hold_depth`` (hold what the
        probes leave open, module docstring step 5; default True), ``record_scene``
        (keep the record of the scene around the surface; default True).
    """

    def __init__(self, geom: IntruderGeometry, m_per_px: float, appearance: str,
                 background=None, **params):
        unknown = set(params) - set(_PARAM_DEFAULTS)
        if unknown:
            raise TypeError(f"unknown pose parameter(s): {', '.join(sorted(unknown))}")
        if appearance not in ("dark", "bright"):
            raise ValueError(f"appearance must be 'dark' or 'bright', got {appearance!r}")
        self.p = {**_PARAM_DEFAULTS, **params}
        self.geom = geom
        self.m_per_px = float(m_per_px)
        self.appearance = appearance
        self.polarity = 1.0 if appearance == "dark" else -1.0
        self.probes = outline_probes(geom, m_per_px, point_spacing_px=self.p["point_spacing_px"],
                                     corner_margin_px=self.p["corner_margin_px"])
        self.area_px = geom.area_m2 / m_per_px ** 2
        self.background = background
        self._fitter: _Fitter | None = None
        self._scene: _SceneRecord | None = None
        self._last_depth_frame: int | None = None
        self._theta_was_held = False   # the history's last tilt was held, not measured
        self._hist_f: list[int] = []
        self._hist_p: list[np.ndarray] = []
        self._hist_tf: list[bool] = []      # the tilt was measured, not held
        self._run = 0  # consecutive tracked frames up to the last one
        self._miss = None  # downsampled frame of the last failed detection
        self._miss_age = 0
        self.next_frame = 0

    # ----------------------------------------------------------------- helpers
    def _fit(self, shape) -> _Fitter:
        if self._fitter is None or (self._fitter.h, self._fitter.w) != tuple(shape):
            surface = self.p["surface_row"]
            if surface is None:
                surface = getattr(self.background, "surface_row", None)
            static = getattr(self.background, "static", None)
            if static is not None and np.shape(static) != tuple(shape):
                static = None
            self._fitter = _Fitter(self.probes, self.polarity, tuple(shape), self.p,
                                   static=static, surface_row=surface,
                                   black_level=getattr(self.background, "black_level", 0.0))
            self._scene = None
            if surface is not None and self.p["record_scene"]:
                base = None
                if static is not None:
                    # the background is trusted as before: in the bed and a few rows above
                    base = np.array(static, np.float32)
                    base[:max(0, int(math.ceil(surface - STATIC_ABOVE_SURFACE_PX)))] = np.nan
                self._scene = _SceneRecord(tuple(shape), surface, self.probes.vertices, base,
                                           self.p["fine_half_width_px"],
                                           SCENE_BELOW_SURFACE_WIDTHS
                                           * 2.0 * self.probes.half_width_px)
                self._fitter.set_static(self._scene.static)
        return self._fitter

    def _schedule(self, first_half_width: int | None) -> list[tuple[int, bool]]:
        fine = [(self.p["fine_half_width_px"], True)] * self.p["fine_iterations"]
        return ([(first_half_width, False)] if first_half_width else []) + fine

    def _remember(self, frames: np.ndarray, poses: np.ndarray, st: _Step) -> None:
        """Append tracked frames (consecutive, following the history) to the history;
        ``st`` their step, whose ``held`` flags say which tilts were measured."""
        if self._hist_f and frames[0] != self._hist_f[-1] + 1:
            self._forget()
        m = len(frames)
        keep = slice(max(0, m - PREDICTION_HISTORY_FRAMES), m)
        self._run += m
        self._hist_f.extend(int(f) for f in frames[keep])
        self._hist_p.extend(np.asarray(poses, float)[keep])
        self._hist_tf.extend(((st.held[:m][keep] & HOLD_THETA) == 0).tolist())
        del (self._hist_f[:-PREDICTION_HISTORY_FRAMES], self._hist_p[:-PREDICTION_HISTORY_FRAMES],
             self._hist_tf[:-PREDICTION_HISTORY_FRAMES])

    def _forget(self) -> None:
        self._hist_f, self._hist_p, self._hist_tf, self._run = [], [], [], 0

    # ------------------------------------------------------- windows of rows
    def _outline_rows(self, poses: np.ndarray) -> tuple[float, float]:
        """Lowest and highest row of the outline over poses (k, 3), a profile's reach
        included (the capture profile: ``capture_half_width_px`` plus the bilinear
        sample's neighbour)."""
        hull = self._fitter._hull if self._fitter is not None else self.probes.vertices
        r = _rotate(hull, poses[:, 2])[..., 1] + poses[:, 1:2]
        reach = float(self.p["capture_half_width_px"]) + 2.0
        return float(r.min()) - reach, float(r.max()) + reach

    def rows_needed(self, start: int, stop: int, shape: tuple[int, int]) -> slice | None:
        """The rows the tracker will read in frames ``[start, stop)``, or None for all.

        Only a chunk that continues a tracked run (its first frame follows the last
        tracked one) is tracked from its prediction alone; its rows are those of the
        outline at the predicted and the last tracked pose, a capture profile's reach
        and :data:`WINDOW_SLACK_PX` around them, and, while the scene around the
        surface is still being recorded, that band's rows. A chunk that starts with a
        detection reads whole frames. Whether the window held is checked afterwards
        (:meth:`within_rows`).

        Parameters
        ----------
        start, stop : int
            The chunk's frames ``[start, stop)``.
        shape : tuple (H, W)
            Frame shape.

        Returns
        -------
        slice or None
            The rows (step 1, within the frame), or None when the chunk needs whole
            frames or the rows would be more than :data:`WINDOW_MAX_FRACTION` of them.
        """
        h = int(shape[0])
        if not (self._hist_f and self._hist_f[-1] == start - 1) or stop <= start \
                or not all(np.all(np.isfinite(p)) for p in self._hist_p[-1:]):
            return None
        pred = self._predict(np.arange(start, stop, dtype=float))
        poses = np.concatenate([pred, np.asarray(self._hist_p[-1:], float)])
        lo, hi = self._outline_rows(poses)
        if not (math.isfinite(lo) and math.isfinite(hi)):
            return None
        r0 = int(math.floor(lo - WINDOW_SLACK_PX))
        r1 = int(math.ceil(hi + WINDOW_SLACK_PX)) + 1
        rec = self._scene
        if rec is not None and not rec.frozen:
            r0, r1 = min(r0, rec.row0), max(r1, rec.row1)
        r0, r1 = max(r0, 0), min(r1, h)
        if r1 <= r0 or r1 - r0 > WINDOW_MAX_FRACTION * h:
            return None
        return slice(r0, r1)

    def within_rows(self, track: "PoseTrack", rows: slice, shape: tuple[int, int]) -> bool:
        """Whether a chunk tracked from the rows ``rows`` alone kept to them: every
        frame tracked (a lost frame is searched for over the whole frame) and the
        outline, a capture profile's reach and :data:`WINDOW_CHECK_SLACK_PX` around
        it, inside the rows (or the window reaching the frame's edge).

        Parameters
        ----------
        track : PoseTrack
            What :meth:`update` returned for the chunk.
        rows : slice
            The rows the chunk was read with (:meth:`rows_needed`).
        shape : tuple (H, W)
            Frame shape.

        Returns
        -------
        bool
            False when the chunk must be tracked again from whole frames (after
            :meth:`restore` to the :meth:`state` before it).
        """
        if len(track) == 0:
            return True
        if not track.visible.all():
            return False
        lo, hi = self._outline_rows(np.stack([track.u_px, track.r_px, track.theta_rad], 1))
        return ((rows.start == 0 or lo - WINDOW_CHECK_SLACK_PX >= rows.start)
                and (rows.stop == int(shape[0]) or hi + WINDOW_CHECK_SLACK_PX < rows.stop - 1))

    def state(self) -> dict:
        """What tracking a chunk changes, for :meth:`restore` (a chunk tracked again)."""
        rec = self._scene
        return {"hist": (list(self._hist_f), list(self._hist_p), list(self._hist_tf)),
                "scalars": (self._run, self._miss, self._miss_age, self.next_frame,
                            self._last_depth_frame, self._theta_was_held),
                "scene": rec if rec is None or rec.frozen else copy.deepcopy(rec),
                "fitter": self._fitter}

    def restore(self, state: dict) -> None:
        """Return to a :meth:`state` (once: the state's scene record is taken over)."""
        self._hist_f, self._hist_p, self._hist_tf = (list(x) for x in state["hist"])
        (self._run, self._miss, self._miss_age, self.next_frame, self._last_depth_frame,
         self._theta_was_held) = state["scalars"]
        self._fitter = state["fitter"]
        rec = self._scene = state["scene"]
        if rec is not None and self._fitter is not None and not rec.frozen:
            self._fitter.set_static(rec.static)

    def _predict(self, frames_idx: np.ndarray) -> np.ndarray:
        """Linear extrapolation of the last tracked frames (constant pose from one frame).

        The tilt is extrapolated from the frames in which it was measured only. A held
        tilt is itself the prediction, and a line through held tilts continues
        whatever trend the history began with: a circular nose whose tail was out of
        view, held at the line through a first detection (its tilt held at
        ``THETA_HOLD_DEFAULT_RAD``) and one measured frame, turned by 65 degrees in 100
        frames while it truly kept its tilt. With fewer than three measured tilts in
        the history the last measured one (or, with none, the last held one) is kept.
        """
        f = np.asarray(self._hist_f, float)
        p = np.asarray(self._hist_p)
        out = self._line(f, p, frames_idx) if len(f) >= 3 else \
            np.repeat(p[-1:], len(frames_idx), axis=0)
        free = np.asarray(self._hist_tf, bool)
        if not free.all():
            if free.sum() >= 3:
                out[:, 2] = self._line(f[free], p[free][:, 2:], frames_idx)[:, 0]
            else:
                out[:, 2] = p[free][-1, 2] if free.any() else p[-1, 2]
        return out

    @staticmethod
    def _line(f: np.ndarray, p: np.ndarray, frames_idx: np.ndarray) -> np.ndarray:
        """The least-squares line through ``p`` (m, k) at the frames ``f``, at ``frames_idx``."""
        # written out (numpy's polyfit goes through an SVD)
        x = f - f[-1]
        xm = x.mean()
        pm = p.mean(axis=0)
        slope = ((x - xm) @ (p - pm)) / np.sum((x - xm) ** 2)
        t = frames_idx - f[-1]
        return slope[None, :] * (t - xm)[:, None] + pm[None, :]

    def _batch_plan(self, remaining: int) -> tuple[int, bool]:
        """Frames in the next batch, and whether its prediction needs a capture step.

        The batch grows with the tracked run (the prediction is only as good as its
        history) and, given the frame rate, is kept short enough that an acceleration
        of ``max_accel_m_s2`` moves the intruder less than the fine profiles can follow
        (``MAX_PREDICTION_ERROR_PX / 3``) at its first frames; beyond that a capture
        step comes first. Further on, each frame starts from the correction the frames
        before it needed (``CARRY_FRAMES``), which follows the prediction's error, so
        the prediction itself need only stay within the capture window
        (``MAX_PREDICTION_ERROR_PX``): should it not, the frame fails and the batch is
        cut there.
        """
        n_hist = len(self._hist_f)
        size = min(self.p["batch_frames"], remaining, max(1, 2 * (self._run - 1)))
        capture = self._run < 3
        fps = self.p["fps"]
        if fps:
            # error of a linear extrapolation over n frames, h ahead: ~a/2 (h + n/2)^2
            a_px = self.p["max_accel_m_s2"] / fps ** 2 / self.m_per_px
            h_fine = (math.sqrt(2.0 * MAX_PREDICTION_ERROR_PX / 3.0 / max(a_px, 1e-12))
                      - 0.5 * n_hist)
            h_capt = math.sqrt(2.0 * MAX_PREDICTION_ERROR_PX / max(a_px, 1e-12)) - 0.5 * n_hist
            if h_fine >= min(size, 8):
                size = min(size, int(h_capt))
            else:
                size, capture = min(size, max(1, int(h_capt))), True
        else:
            capture = True
        return max(1, size), capture

    def _unchanged_since_miss(self, frame: np.ndarray) -> bool:
        """True when the frame looks like the last one in which nothing was found.

        A long stretch without the intruder (before it enters) then costs a downsampled
        comparison per frame instead of a full search: the search runs again once the
        frame has changed, over more than half the least visible intruder area, by more
        than ``MISS_CHANGE_FRACTION`` of the frame's level range.
        """
        f = max(1, int(round(2.0 * self.probes.half_width_px / DETECT_WIDTH_PX)))
        h, w = frame.shape
        hs, ws = max(1, h // f), max(1, w // f)
        small = cv2.resize(np.asarray(frame[: hs * f, : ws * f], np.float32), (ws, hs),
                           interpolation=cv2.INTER_AREA)
        last = self._miss
        self._miss_age += 1
        if last is None or last.shape != small.shape or self._miss_age > MISS_RETRY_FRAMES:
            self._miss, self._miss_age = small, 0
            return False
        lo, hi = np.percentile(last, [0.5, 99.5])
        changed = np.abs(small - last) > MISS_CHANGE_FRACTION * max(hi - lo, 1e-6)
        if changed.sum() * f * f > 0.5 * self.p["min_visible_fraction"] * self.area_px:
            self._miss, self._miss_age = small, 0
            return False
        return True

    def _detect_one(self, frame: np.ndarray) -> tuple[np.ndarray, _Step | None, bool]:
        """Coarse search + refinement of one frame."""
        fit = self._fit(frame.shape)
        if self._miss is not None and self._unchanged_since_miss(frame):
            return np.full(3, np.nan), None, False
        cands = detect_pose(frame, self.probes, self.appearance, area_px=self.area_px,
                            background=self.background,
                            min_visible_fraction=self.p["min_visible_fraction"])
        cap = self.p["capture_half_width_px"]
        sched = [(DETECT_HALF_WIDTH_PX, False), (cap, False), (cap, False)] \
            + self._schedule(None) + self._schedule(None)
        for cand in cands[:DETECT_MAX_CANDIDATES]:
            pose, st, good = fit.refine(frame[None], cand[None], sched)
            # a first detection must explain most of the visible outline: a straight
            # edge of the scene (the bed surface) can hold one side of a wrong pose
            if good[0] and st.n_inliers[0] >= DETECT_MIN_INLIER_FRACTION * st.n_inframe[0]:
                self._miss = None
                return pose[0], st, True
        self._unchanged_since_miss(frame)  # remember what this miss looked like
        return np.full(3, np.nan), None, False

    # ----------------------------------------------------------------- main loop
    def update(self, frames: np.ndarray, start: int | None = None) -> PoseTrack:
        """Track the next chunk of frames.

        Parameters
        ----------
        frames : ndarray, shape (n, H, W)
            Consecutive frames (native dtype; nothing is converted but the samples).
        start : int, optional
            Index of the first frame (defaults to following the previous chunk).

        Returns
        -------
        PoseTrack
            The pose in each of the ``n`` frames.
        """
        frames = np.asarray(frames)
        if frames.ndim == 2:
            frames = frames[None]
        if frames.ndim != 3:
            raise ValueError(f"frames must be (n, H, W), got shape {frames.shape}")
        start = self.next_frame if start is None else int(start)
        n = len(frames)
        out = PoseTrack.empty(n)
        fit = self._fit(frames.shape[1:])
        i = 0
        while i < n:
            g = start + i
            if not (self._hist_f and self._hist_f[-1] == g - 1):
                pose, st, good = self._detect_one(frames[i])
                if good:
                    self._accept(out, i, frames[i:i + 1], pose[None], st, fit, start)
                    self._remember(np.array([g]), pose[None], st)
                i += 1
                continue
            bsz, capture = self._batch_plan(n - i)
            idx = np.arange(g, g + bsz)
            pred = self._predict(idx.astype(float))
            cap = self.p["capture_half_width_px"] if capture else None
            pose, st, good = fit.refine(frames[i:i + bsz], pred, self._schedule(cap), prior=True,
                                        depth_gap=self._depth_gap(idx),
                                        depth_sigma=self._hold_sigma,
                                        theta_prior=not self._theta_was_held, carry=True)
            n_ok = bsz if good.all() else int(np.argmin(good))
            # a frame whose depth is held at the prediction is redone after the frames
            # before it are in the history, so that it is held at the best prediction
            held_r = np.flatnonzero((st.held[:n_ok] & HOLD_DEPTH) != 0)
            if len(held_r) and held_r[0] > 0:
                n_ok = int(held_r[0])
            if n_ok:
                self._accept(out, i, frames[i:i + n_ok], pose[:n_ok], st, fit, start)
                self._remember(idx[:n_ok], pose[:n_ok], st)
                i += n_ok
                continue
            # the first frame of the batch failed: retry it alone with a capture step
            # from the last good pose; if that fails too, the next frame is a detection
            pose1, st1, good1 = fit.refine(frames[i:i + 1], pred[:1],
                                           self._schedule(self.p["capture_half_width_px"])
                                           + self._schedule(None), prior=True,
                                           depth_gap=self._depth_gap(idx[:1]),
                                           depth_sigma=self._hold_sigma,
                                           theta_prior=not self._theta_was_held)
            if good1[0]:
                self._accept(out, i, frames[i:i + 1], pose1, st1, fit, start)
                self._remember(idx[:1], pose1, st1)
            else:
                self._forget()
            i += 1
        self.next_frame = start + n
        return out

    def _accept(self, out: PoseTrack, i: int, frames: np.ndarray, pose: np.ndarray, st: _Step,
                fit: _Fitter, start: int) -> None:
        """Store tracked frames ``i, i+1, ...`` (global index ``start + i``) and record
        the scene around them."""
        m = len(pose)
        idx = start + i + np.arange(m)
        # the last frame with a measured depth before each frame (this batch's included)
        measured = st.ok[:m] & ((st.held[:m] & HOLD_DEPTH) == 0)
        last = np.where(measured, idx, -1)
        last = np.maximum.accumulate(np.concatenate(
            [[-1 if self._last_depth_frame is None else self._last_depth_frame], last]))[:-1]
        self._store(out, i, pose, st, fit, self._depth_sigma(idx, last))
        seen = out.visible[i:i + m] & ~out.r_held[i:i + m]
        if seen.any():
            self._last_depth_frame = int(idx[np.flatnonzero(seen)[-1]])
        self._theta_was_held = bool(st.held[m - 1] & HOLD_THETA)
        rec = self._scene
        if rec is not None and rec.add(frames, pose, out.visible[i:i + m]):
            fit.set_static(rec.static)

    def _depth_gap(self, idx: np.ndarray) -> np.ndarray | None:
        """Frames from the last measured depth to each of ``idx`` (None: none measured)."""
        return None if self._last_depth_frame is None else idx - self._last_depth_frame

    def _hold_sigma(self, h):
        """Standard uncertainty of a depth held at the prediction ``h`` frames past the
        last measured one [px]: the error of the linear extrapolation over the history
        for an acceleration of ``max_accel_m_s2`` (as in :meth:`_batch_plan`)."""
        fps = self.p["fps"]
        if not fps:
            return np.inf * np.ones_like(np.asarray(h, float))
        a_px = self.p["max_accel_m_s2"] / fps ** 2 / self.m_per_px
        return 0.5 * a_px * (np.maximum(h, 1) + 0.5 * PREDICTION_HISTORY_FRAMES) ** 2

    def _depth_sigma(self, idx: np.ndarray, last: np.ndarray) -> np.ndarray:
        """:meth:`_hold_sigma` for the frames ``idx``, ``last`` the last frame before
        each whose depth was measured (-1: none)."""
        return np.where(last >= 0, self._hold_sigma(idx - last), np.inf)

    def _store(self, out: PoseTrack, i: int, pose: np.ndarray, st: _Step, fit: _Fitter,
               depth_sigma: np.ndarray) -> None:
        """Write the poses of consecutive frames ``i, i+1, ...`` into ``out``."""
        m = len(pose)
        sl = slice(i, i + m)
        held_th = (st.held[:m] & HOLD_THETA) != 0
        held_r = (st.held[:m] & HOLD_DEPTH) != 0
        sig = st.sigma[:m].copy()
        # held parameters: their stated uncertainty (a held tilt also moves u and r)
        sig[held_th, :2] = np.hypot(sig[held_th, :2],
                                    st.sens[:m][held_th] * THETA_HOLD_SIGMA_RAD)
        sig[held_th, 2] = THETA_HOLD_SIGMA_RAD
        sig[held_r, 1] = np.hypot(sig[held_r, 1], depth_sigma[held_r])
        ok = fit.precise(st)[:m] & (~held_r | (sig[:, 1] <= self.p["max_pose_sigma_px"]))
        out.u_px[sl], out.r_px[sl], out.theta_rad[sl] = np.where(ok[:, None], pose, np.nan).T
        out.residual[sl] = np.where(ok, st.rms[:m], np.nan)
        out.visible[sl] = ok
        out.n_probes[sl] = np.where(ok, st.n_inliers[:m], 0)
        out.sigma_u_px[sl], out.sigma_r_px[sl], out.sigma_theta_rad[sl] = sig.T
        out.theta_held[sl] = ok & held_th
        out.r_held[sl] = ok & held_r
        out.partly_out[sl] = fit.partly_out(pose)


def _iter_chunks(stack_or_chunks, chunk_size: int) -> Iterator[tuple[int, np.ndarray]]:
    """(start, frames) pairs from an array, a FrameStack or an iterable of pairs/arrays."""
    if isinstance(stack_or_chunks, np.ndarray):
        arr = stack_or_chunks[None] if stack_or_chunks.ndim == 2 else stack_or_chunks
        for s in range(0, len(arr), chunk_size):
            yield s, arr[s:s + chunk_size]
        return
    if hasattr(stack_or_chunks, "chunks"):
        yield from stack_or_chunks.chunks(chunk_size)
        return
    pos = 0
    for item in stack_or_chunks:
        if isinstance(item, tuple):
            s, arr = item
        else:
            s, arr = pos, item
        arr = np.asarray(arr)
        arr = arr[None] if arr.ndim == 2 else arr
        yield int(s), arr
        pos = int(s) + len(arr)


def track_pose(stack_or_chunks, geom: IntruderGeometry, m_per_px: float, appearance: str,
               background=None, *, chunk_size: int = 256, **params) -> PoseTrack:
    """Centre of mass and tilt of the intruder in every frame of a stack.

    Parameters
    ----------
    stack_or_chunks : ndarray (n, H, W), FrameStack, or iterable
        The frames: an array, anything with ``chunks(chunk_size)`` (a
        :class:`photoimpact.frames.FrameStack`), or an iterable of ``(start, frames)``
        pairs or of consecutive frame arrays.
    geom : IntruderGeometry
        The scene's intruder.
    m_per_px : float
        Scale [m/px].
    appearance : {"dark", "bright"}
        The intruder's contrast (scene ``intruder.appearance``).
    background : Background, optional
        The pre-impact background (strongly advised, see :class:`PoseTracker`).
    chunk_size : int
        Frames read at a time from a stack.
    **params
        See :class:`PoseTracker`.

    Returns
    -------
    PoseTrack
        One entry per frame, in stack order.
    """
    tracker = PoseTracker(geom, m_per_px, appearance, background, **params)
    parts = []
    expected = 0
    for s, arr in _iter_chunks(stack_or_chunks, chunk_size):
        if s != expected:
            raise ValueError(f"chunks must be consecutive: expected frame {expected}, got {s}")
        parts.append(tracker.update(arr, s))
        expected = s + len(arr)
    return PoseTrack.concatenate(parts)


# ---------------------------------------------------------------------------
# impact and stop

#: Frames of free fall before contact used for the impact fit (a parabola: nothing
#: but gravity acts on the intruder before its lowest point reaches the bed).
DEFAULT_IMPACT_FIT_FRAMES = 60
#: Frames whose lowest point lies closer than this above the bed surface are left out
#: of the impact fit [px]: there the intruder's edge and the surface line merge in the
#: optics' blur (a flat bottom is then hardly measurable).
DEFAULT_IMPACT_GUARD_PX = 2.0
#: Fewest frames for the parabola (fewer: straight line through the last ones).
MIN_IMPACT_FIT_FRAMES = 5
#: Residuals of the impact fit beyond this many robust sigmas are dropped (once).
IMPACT_REJECT_SIGMAS = 4.0
#: Time over which the speed is measured for the stop [s]: 1 ms, ~40 frames at the
#: paper's 40 kHz, short against the 20-150 ms of a stop (Clark et al. 2015, Fig. 2).
DEFAULT_STOP_WINDOW_S = 1.0e-3
#: The intruder is at rest when its speed stays below this many standard deviations of
#: the speed's noise (measured on the track) ...
DEFAULT_STOP_SPEED_SIGMAS = 5.0
#: ... for at least this long [s].
DEFAULT_MIN_REST_S = 2.0e-3


@dataclass(frozen=True)
class ImpactFit:
    """The impact instant found from the track.

    Attributes
    ----------
    frame : float
        Fractional frame index at which the lowest point reaches the bed surface.
    t_s : ndarray
        Time of every frame relative to impact [s].
    v0_px_per_frame : float
        Vertical speed of the centre of mass at impact from the free-fall parabola
        [px/frame] (``v0 [m/s] = v0_px_per_frame * m_per_px * fps``).
    n_fit : int
        Frames that entered the fit.
    residual_px : float
        RMS residual of the fit [px].
    """

    frame: float
    t_s: np.ndarray
    v0_px_per_frame: float
    n_fit: int
    residual_px: float


def lowest_rows(track: PoseTrack, geom: IntruderGeometry, m_per_px: float,
                frames: np.ndarray | None = None) -> np.ndarray:
    """Image row of the outline's lowest point in the given frames (NaN where not seen).

    :meth:`IntruderGeometry.lowest_depth_m` at each frame's tilt, for all frames at once.
    """
    idx = np.arange(len(track)) if frames is None else np.asarray(frames, int)
    out = np.full(len(idx), np.nan)
    seen = idx[track.visible[idx]]
    if len(seen):
        # lowest_depth_m for every frame at once: the largest depth z' = -x sin + z cos
        # of the body outline's vertices (geometry.rotation_matrix's second row)
        th = track.theta_rad[seen].astype(float)
        depth = np.max(geom.outline_body @ np.stack([-np.sin(th), np.cos(th)]), axis=0)
        out[track.visible[idx]] = track.r_px[seen] + depth / m_per_px
    return out


def _free_fall_fit(x: np.ndarray, y: np.ndarray, accel: float) -> tuple[np.ndarray, np.ndarray]:
    """``y = c0 + c1 x + accel x^2 / 2`` with known ``accel``, by least squares with
    outlier rejection; returns the polynomial (highest power first) and the kept mask."""
    yy = y - 0.5 * accel * x * x
    keep = np.ones(len(x), bool)
    lin = np.polyfit(x, yy, 1)
    for _ in range(3):
        res = yy - np.polyval(lin, x)
        scale = 1.4826 * np.median(np.abs(res[keep] - np.median(res[keep]))) + 1e-9
        new = np.abs(res) <= IMPACT_REJECT_SIGMAS * scale
        if new.sum() < 3 or np.array_equal(new, keep):
            break
        keep = new
        lin = np.polyfit(x[keep], yy[keep], 1)
    return np.array([0.5 * accel, lin[0], lin[1]]), keep


def fit_impact(track: PoseTrack, geom: IntruderGeometry, m_per_px: float, surface_row: float,
               fps: float, *, gravity_m_s2: float = STANDARD_GRAVITY_M_S2,
               fit_frames: int = DEFAULT_IMPACT_FIT_FRAMES,
               guard_px: float = DEFAULT_IMPACT_GUARD_PX, source: str = "frames"
               ) -> ImpactFit:
    """The instant the intruder's lowest point reaches the bed surface.

    The row of the lowest point of the tilted outline (``r + lowest_depth_m(theta) /
    m_per_px``) is fitted, over the last ``fit_frames`` visible frames before it comes
    within ``guard_px`` of ``surface_row``, with the free-fall parabola (acceleration
    ``gravity_m_s2``, so only the position and the speed are fitted; outliers
    rejected), and the parabola is solved for ``surface_row``: the impact instant,
    interpolated between frames. The centre of mass's row is fitted the same way
    for the speed at impact. The fit uses only frames before contact
    because the bed decelerates the intruder as soon as it touches. With fewer than
    ``MIN_IMPACT_FIT_FRAMES`` such frames a straight line through the frames on
    both sides of the crossing is used.

    Parameters
    ----------
    track : PoseTrack
    geom : IntruderGeometry
    m_per_px : float
        Scale [m/px].
    surface_row : float
        Row of the undisturbed bed surface (``bed.surface_row``).
    fps : float
        Frame rate [1/s].
    gravity_m_s2 : float
        Gravitational acceleration (``bed.gravity_m_s2``).
    fit_frames : int
        Most free-fall frames in the fit.
    guard_px : float
        Frames closer than this to the surface are left out of the parabola [px].
    source : str
        Name of the stack for error messages.

    Returns
    -------
    ImpactFit

    Raises
    ------
    InputError
        When the intruder is never seen, never reaches the bed surface, is already
        in the bed when first seen, or the fit fails.
    """
    vis = np.flatnonzero(track.visible)
    if len(vis) == 0:
        raise InputError(f"{source}: the intruder was not found in any frame")
    # a first pass at the median tilt locates the crossing; exact rows around it
    th_med = float(np.nanmedian(track.theta_rad[vis]))
    approx = track.r_px[vis] + geom.lowest_depth_m(th_med) / m_per_px
    margin = 0.25 * geom.width_m / m_per_px  # tilt changes the lowest point by less
    cand = np.flatnonzero(approx >= surface_row - margin)
    if len(cand) == 0:
        raise InputError(f"{source}: the intruder never reaches the bed surface (row "
                         f"{surface_row:g}; its lowest point gets to row {np.max(approx):.1f})")
    lo = max(0, cand[0] - fit_frames - 10)
    window = vis[lo:]
    low = lowest_rows(track, geom, m_per_px, window)
    below = np.flatnonzero(low >= surface_row)
    if len(below) == 0:
        raise InputError(f"{source}: the intruder never reaches the bed surface (row "
                         f"{surface_row:g}; its lowest point gets to row {np.nanmax(low):.1f})")
    k_after = int(window[below[0]])
    before = window[:below[0]]
    if len(before) == 0 or k_after == vis[0]:
        raise InputError(f"{source}: the intruder is already in the bed when first seen "
                         f"(frame {k_after}): the impact is not in the recording")
    low_before = low[:below[0]]
    use = low_before < surface_row - guard_px
    fx, fy = before[use][-fit_frames:].astype(float), low_before[use][-fit_frames:]
    rx = track.r_px[before[use][-fit_frames:]]
    k_before = int(before[-1])
    impact = np.nan
    v0 = np.nan
    resid = np.nan
    n_fit = 0
    g_px = gravity_m_s2 / (m_per_px * fps * fps)   # [px/frame^2]
    if len(fx) >= MIN_IMPACT_FIT_FRAMES:
        x0 = fx[-1]
        coef, keep = _free_fall_fit(fx - x0, fy, g_px)
        roots = np.roots(coef - np.array([0.0, 0.0, surface_row]))
        roots = np.real(roots[np.abs(np.imag(roots)) < 1e-9]) + x0
        # the root in the gap between the last free-fall frame and the first in the bed
        ok = roots[(roots >= fx[-1] - 1.0) & (roots <= k_after + 1.0)]
        if len(ok):
            impact = float(ok.min())
            n_fit = int(keep.sum())
            resid = float(np.sqrt(np.mean((fy[keep] - np.polyval(coef, fx[keep] - x0)) ** 2)))
            cr, _ = _free_fall_fit(fx - x0, rx, g_px)
            v0 = float(np.polyval(np.polyder(cr), impact - x0))
    if not np.isfinite(impact):
        # too few free-fall frames (or a failed parabola): straight line across the crossing
        y0 = lowest_rows(track, geom, m_per_px, [k_before])[0]
        y1 = low[below[0]]
        if not (np.isfinite(y0) and np.isfinite(y1) and y1 > y0):
            raise InputError(f"{source}: cannot locate the impact between frames {k_before} "
                             f"and {k_after}")
        impact = k_before + (surface_row - y0) / (y1 - y0) * (k_after - k_before)
        v0 = (track.r_px[k_after] - track.r_px[k_before]) / (k_after - k_before)
        n_fit = 2
        resid = 0.0
    if not (np.isfinite(impact) and np.isfinite(v0)):
        raise InputError(f"{source}: the impact fit failed near frame {k_after}")
    t_s = (np.arange(len(track)) - impact) / float(fps)
    return ImpactFit(frame=impact, t_s=t_s, v0_px_per_frame=v0, n_fit=n_fit,
                     residual_px=resid)


def find_impact(track: PoseTrack, geom: IntruderGeometry, m_per_px: float,
                surface_row: float, fps: float, **kwargs) -> tuple[float, np.ndarray]:
    """Impact frame (fractional) and the time of every frame since impact [s].

    See :func:`fit_impact` for the method, parameters and errors.

    Returns
    -------
    impact_frame : float
    t_s : ndarray
    """
    fit = fit_impact(track, geom, m_per_px, surface_row, fps, **kwargs)
    return fit.frame, fit.t_s


def _fill_gaps(y: np.ndarray) -> np.ndarray:
    """Linear interpolation over NaN entries (ends held)."""
    good = np.isfinite(y)
    if good.all() or not good.any():
        return y
    idx = np.arange(len(y))
    return np.interp(idx, idx[good], y[good])


def find_stop(track: PoseTrack, impact_frame: float, fps: float, *,
              window_s: float = DEFAULT_STOP_WINDOW_S,
              speed_sigmas: float = DEFAULT_STOP_SPEED_SIGMAS,
              min_rest_s: float = DEFAULT_MIN_REST_S) -> tuple[float, float]:
    """The instant after which the intruder stays at rest.

    The speed of the centre of mass is the slope of a straight line fitted to ``u`` and
    ``r`` over ``window_s`` (Savitzky-Golay derivative). The noise of that speed follows
    from the position noise, measured on the track itself (median absolute second
    difference). The intruder is at rest from the first frame after impact from which
    the speed stays below ``speed_sigmas`` times that noise for ``min_rest_s``. The
    stop instant is then refined between frames by fitting the arrival at rest,
    ``s(t) = s_stop - a (t_stop - t)^2 / 2`` before ``t_stop`` and ``s_stop`` after it
    (constant deceleration to rest), to the position along the last motion.

    Parameters
    ----------
    track : PoseTrack
    impact_frame : float
        From :func:`find_impact`.
    fps : float
        Frame rate [1/s].
    window_s : float
        Speed window [s].
    speed_sigmas : float
        Rest threshold in standard deviations of the speed noise.
    min_rest_s : float
        Least duration of the rest [s].

    Returns
    -------
    stop_frame : float
        Fractional frame index of the stop (NaN if the intruder does not come to
        rest within the recording).
    t_stop_s : float
        Stop time since impact [s] (NaN likewise).
    """
    from scipy.signal import savgol_filter

    n = len(track)
    start = max(0, int(math.ceil(impact_frame))) if np.isfinite(impact_frame) else 0
    w = max(5, int(round(window_s * fps)) | 1)
    n_rest = max(2, int(math.ceil(min_rest_s * fps)))
    u = _fill_gaps(track.u_px.astype(float))
    r = _fill_gaps(track.r_px.astype(float))
    seen = np.flatnonzero(track.visible)
    if len(seen) == 0 or n - start < w + n_rest:
        return np.nan, np.nan
    last = int(seen[-1]) + 1
    u, r = u[start:last], r[start:last]
    m = len(u)
    if m < w + n_rest:
        return np.nan, np.nan
    vu = savgol_filter(u, w, 1, deriv=1, mode="interp")
    vr = savgol_filter(r, w, 1, deriv=1, mode="interp")
    speed = np.hypot(vu, vr)
    # position noise from second differences (the motion's own curvature per frame^2 is
    # far smaller), speed noise of a w-point linear fit
    d2 = np.concatenate([np.diff(u, 2), np.diff(r, 2)])
    sigma_x = 1.4826 * np.median(np.abs(d2)) / math.sqrt(6.0)
    sigma_v = sigma_x * math.sqrt(12.0 / (w * (w * w - 1.0)))
    thr = speed_sigmas * max(sigma_v, 1e-9)
    slow = speed < thr
    # first frame from which n_rest frames in a row are slow
    run = np.convolve(slow.astype(int), np.ones(n_rest, int), mode="valid")
    full = np.flatnonzero(run == n_rest)
    if len(full) == 0:
        return np.nan, np.nan
    f0 = int(full[0])
    if f0 == 0:
        stop = float(start)
        return stop, (stop - impact_frame) / fps if np.isfinite(impact_frame) else np.nan
    # refine: constant deceleration into rest, fitted along the direction of the last motion
    lo, hi = max(0, f0 - 2 * w), min(m, f0 + 2 * w)
    d = np.array([u[hi - 1] - u[lo], r[hi - 1] - r[lo]])
    d = d / max(np.hypot(*d), 1e-12)
    s = d[0] * u[lo:hi] + d[1] * r[lo:hi]
    t = np.arange(lo, hi, dtype=float)

    def sse(ts):
        # least squares of s = c0 + c1 x for every grid point at once (closed form of
        # the straight-line fit: the residual is what x leaves of s's variance)
        x = np.minimum(t[None, :] - ts[:, None], 0.0) ** 2
        xc = x - x.mean(axis=1, keepdims=True)
        sc = s - s.mean()
        sxx = np.einsum("ij,ij->i", xc, xc)
        sxs = xc @ sc
        explained = np.divide(sxs * sxs, sxx, out=np.zeros_like(sxx), where=sxx > 0)
        return np.maximum(float(sc @ sc) - explained, 0.0)

    grid = np.arange(max(lo, f0 - 1.5 * w), min(hi - 1, f0 + w), 0.25)
    if len(grid) == 0:
        ts = float(f0)
    else:
        costs = sse(grid)
        j = int(np.argmin(costs))
        ts = float(grid[j])
        if 0 < j < len(grid) - 1:  # parabola through the three best grid points
            c0, c1, c2 = costs[j - 1:j + 2]
            den = c0 - 2 * c1 + c2
            if den > 0:
                ts += 0.25 * 0.5 * (c0 - c2) / den
    stop = start + ts
    t_stop = (stop - impact_frame) / fps if np.isfinite(impact_frame) else np.nan
    return float(stop), float(t_stop)

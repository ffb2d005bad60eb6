"""Configuration of the MRC engine: one frozen dataclass with the paper's defaults.

The ``paper`` preset reproduces the method of Yang et al. as published: Shi-Tomasi corners,
pyramidal Lucas-Kanade with its status flag only, Pearson threshold ``rho_th = 0.9`` and the
Gaussian 3-sigma outlier filter (GOF). Improvements are separate, named options that are
off in the ``paper`` preset and switched on by the ``robust`` preset.

Faithful first: both presets keep the *fallback* on (``fallback=True``), a graceful
degradation that is not in the paper but acts only where the paper's method gives no
answer at all, and always marks what it produced as low-confidence:

* tier 1, ``"floor"``: when no (vascular, non-vascular) pair passes ``rho_th`` (the paper
  stops with a :class:`~mrc.errors.ModelError`), the model is made of each vascular
  corner's best pairs above ``fallback_rho_floor`` (at most ``fallback_max_pairs``), fitted
  by the same least squares; and on a live frame the paper model would report lost because
  too few of its vascular corners can be predicted, the missing corners are predicted from
  such floor pairs;
* tier 2, ``"affine"``: when the floor gives nothing either (or still too few corners),
  the missing vascular flows come from a RANSAC affine fit of the tracked non-vascular
  corners' flows;
* tier 3, ``"global"`` (``fallback_global``, the robust preset only): a frame whose
  non-vascular tracking is too thin for the paper (``min_tracked_nonvascular_fraction``)
  goes through the tiers above instead of being lost, and where the affine fit fails too,
  one global motion moves the roadmap: a similarity fit of the tracked corners, or a
  phase correlation of the frame with the reference.

Wherever the paper's own model produces a roadmap, the result is bit-for-bit the paper's.
Without ``fallback_global`` a frame whose non-vascular tracking failed stays ``lost`` (no
roadmap); with it, a frame is lost only when no tier predicts anything.
``fallback=False`` restores the strict behaviour (ModelError, lost frames).
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from typing import Any

from mrc.errors import InputError

__all__ = ["DEFAULT_PRESET", "MASK_MAPPINGS", "PRESETS", "MRCConfig"]

#: The ways the reference mask can be mapped (``MRCConfig.mask_mapping``,
#: :class:`mrc.engine.warp.MaskMapper`).
MASK_MAPPINGS = ("remap", "contour")

#: The preset of the CLI, the app and the API when none is named: ``robust``. On phantoms
#: built on real X-ray backgrounds the paper's method does worse than a static roadmap
#: (its LK status flag passes bad tracks on low-contrast texture), the robust preset does
#: not; docs/RESULTS.md gives the numbers. ``--preset paper`` / ``MRCConfig.paper()`` is the
#: method exactly as published.
DEFAULT_PRESET = "robust"


@dataclass(frozen=True, kw_only=True)
class MRCConfig:
    """Parameters of the MRC pipeline.

    Parameters
    ----------
    max_vascular_corners : int
        Shi-Tomasi corner budget inside the (dilated) vessel mask.
    max_nonvascular_corners : int
        Shi-Tomasi corner budget outside the vessel mask.
    quality_level : float
        Shi-Tomasi quality level, relative to the best corner response (OpenCV).
    min_distance : float
        Minimum distance between corners, pixels.
    block_size : int
        Shi-Tomasi neighbourhood size, pixels.
    vessel_dilation_px : int
        The vessel mask is dilated by this radius before taking vascular corners, so
        corners on the vessel wall (where the gradient is) are counted as vascular.
    nonvascular_margin_px : int
        Non-vascular corners keep at least this distance from the vessel mask.
    fov_margin_px : int
        Corners keep this distance from the border of the field-of-view mask.
    min_vascular_corners, min_nonvascular_corners : int
        Fewer corners than this is an error (:class:`~mrc.errors.NotEnoughCornersError`).
    lk_win_size : int
        Lucas-Kanade window side, pixels (OpenCV default 21).
    lk_max_level : int
        Number of pyramid levels above the base image (OpenCV ``maxLevel``).
    lk_max_iter, lk_epsilon : int, float
        Lucas-Kanade stopping criteria.
    fb_max_error : float or None
        Forward-backward check: a track is kept only if tracking it back to the reference
        lands within this many pixels of where it started. ``None`` (paper) keeps every
        point with LK status 1.
    fb_noise_scale : float or None
        Not in the paper (None; 10 in the robust preset). With ``fb_max_error``, the
        forward-backward threshold follows the tracking noise of the run: at learning, the
        non-vascular corners are tracked from the reference into its neighbouring
        contrasted frames (motion there is small, so their forward-backward error is the
        image noise, texture and compression of the run as Lucas-Kanade sees them), and
        the threshold is ``fb_noise_scale`` times the median of those errors, at most
        ``fb_noise_max_px``, and never below ``fb_max_error``
        (:func:`mrc.engine.fb_threshold.fb_threshold_of_run`; the value used is
        ``Compensator.fb_threshold_px``).
    fb_noise_max_px : float
        The largest threshold ``fb_noise_scale`` may give, pixels (> 0; a value below
        ``fb_max_error`` leaves ``fb_max_error``).
    lk_warm_start : bool
        Not in the paper (False). Track the contrasted frames outwards from the reference,
        each starting from its neighbour's tracks with ``lk_warm_max_level`` pyramid levels
        (points that fail are tracked again from scratch): the same LK estimate, found
        with less work.
    lk_warm_max_level : int
        Pyramid levels of a warm-started track of the contrasted frames.
    lk_warm_retry : bool
        With ``lk_warm_start``: the contrasted-frame points that fail their warm-started
        track (LK status, the image border, the forward-backward check) are tracked again
        from scratch with the full pyramid (True, as before this field existed). False
        keeps the warm result, failed, which shortens learning a little and costs accuracy
        (measured in ``docs/ENGINE.md``, "Presets").
    lk_warm_from_reference : bool
        With ``lk_warm_start``: the two contrasted frames next to the reference start
        warm too, from the reference positions (the reference's own tracks, zero flow),
        instead of from scratch with the full pyramid (False, as before this field
        existed). The step between neighbouring contrasted frames is small, and a cold
        full-pyramid pass costs several warm ones (``docs/ENGINE.md``, "Speed in session
        8: learning").
    lk_live_warm_start : bool
        Not in the paper (False; True in the robust preset). Each live frame is still
        tracked from the reference (the paper's estimate, no drift) but starts from the
        previous live frame's tracks with ``lk_live_warm_max_level`` pyramid levels; points
        that fail (LK status, the image border, the forward-backward check) and those the
        previous frame lost are tracked again from scratch with the full pyramid. With
        ``fb_max_error`` the backward pass is warm-started too, from the tracked positions
        moved back by the step from the previous frame. Makes ``predict`` depend on the
        order of the frames: the first live frame, a frame after a lost one, and a frame
        after ``reset_live_tracking()`` start cold
        (:class:`~mrc.engine.compensator.LiveCornerTracking`). Measured in
        ``docs/ENGINE.md`` ("Warm-started live tracking"): faster, and more accurate on
        breaths deeper than the contrasted ones, where a track started from scratch can
        lock onto a static edge.
    lk_live_warm_max_level : int
        Pyramid levels of a warm-started live track (0: the base image only; the step
        between two live frames is small).
    lk_live_warm_min_tracked : float
        When fewer than this share of the warm-started live tracks pass (a sudden jump:
        the patient moved, the table was shifted), the whole frame is tracked again from
        scratch, so no track that a one-level pass settled wrongly is kept and carried
        into the next frames (measured on the bulk-shift stress case, docs/ENGINE.md).
    rho_th : float
        Pearson threshold of Algorithm 1 (paper: 0.9).
    gof : bool
        Apply the Gaussian outlier filter of Algorithm 2 (paper: True; False is the paper's
        ablation "without GOF").
    gof_sigma : float
        Width of the GOF bound in standard deviations (paper: 3).
    min_valid_vascular_fraction : float
        A live frame is reported as lost when fewer than this share of the modelled vascular
        corners get a prediction.
    min_tracked_nonvascular_fraction : float
        A live frame is reported as lost when fewer than this share of the non-vascular
        corners are tracked.
    locality_sigma_px : float or None
        Not in the paper (None). Weights each selected pair by a Gaussian of the distance
        between its two corners (pixels), so nearby tissue dominates the prediction.
    model_through_origin : bool
        Not in the paper (False, both presets). Fit each pair's lines through the origin
        (no intercept): the flows are zero at the reference by definition, and a free
        intercept makes the slope noisier, which live breaths beyond the trained range
        multiply (:func:`mrc.engine.model.fit_motion_model`).
    pair_model_2d : bool
        Not in the paper (False, both presets). Each selected pair maps the non-vascular
        corner's whole 2-D flow to the vascular one, ``d_v = A d_n + b`` with ``A`` 2x2
        (least squares over the contrasted frames; through the origin with
        ``model_through_origin``), instead of one line per axis. The pairs and their
        weights are the paper's. Two breathing modes that mix differently in the live
        breaths than in the contrasted ones are followed by ``A`` and not by per-axis lines
        (:func:`mrc.engine.model.fit_motion_model`, docs/ENGINE.md).
    pair_model_ridge : float
        Strength (>= 0, dimensionless: a share of the pair's non-vascular motion energy) of
        the prior pulling ``A`` towards the paper's per-axis lines; a pair whose
        non-vascular corner moved along one direction only keeps the paper's lines there.
    pair_model_prior : {"lines", "identity"}
        What that ridge pulls ``A`` towards: ``"lines"``, the paper's per-axis slopes;
        ``"identity"``, ``I`` (the vessel moves as its partner's tissue, plus a fitted
        offset), which does not carry the slopes' fitting error into breaths deeper than
        the contrasted ones (docs/ENGINE.md).
    max_beyond_range : float or None
        Not in the paper (None, both presets: never). A live frame is reported as lost
        when its non-vascular corners moved (median over the tracked ones, along the
        direction each moved most in the contrasted frames) more than this many times as
        far as in any contrasted frame (> 1): the pair model extrapolates there
        (:class:`mrc.engine.subspace.TrainingRange`, docs/ENGINE.md).
    nonvascular_subspace_rank : int or None
        Not in the paper (None, both presets). Learn this many flow fields of the
        non-vascular corners from the contrasted frames' tracks (leading singular vectors)
        and, in every live frame, drop the tracks that depart from a robust fit of them by
        more than ``nonvascular_subspace_px + nonvascular_subspace_rel * |fitted flow|``
        (:mod:`mrc.engine.subspace`). Catches tracks that pass LK's status and the
        forward-backward check but follow the static collimator edge, a static structure or
        a wrong texture match, which make the worst frames when the live breath is deeper
        than the contrasted ones (docs/ENGINE.md).
    nonvascular_subspace_px : float
        Absolute tolerance of that check, pixels (> 0).
    nonvascular_subspace_rel : float
        Relative tolerance of that check, share of the fitted flow (>= 0).
    vascular_prior_neighbours : int or None
        Not in the paper (None, both presets). A smoothness prior across neighbouring
        vascular corners: a predicted vascular flow that departs from the median of its
        this many nearest vascular corners' flows by more than ``vascular_prior_px +
        vascular_prior_rel * |median|`` is replaced by the median
        (:class:`mrc.engine.subspace.VascularNeighbours`).
    vascular_prior_px : float
        Absolute tolerance of the prior, pixels (> 0).
    vascular_prior_rel : float
        Relative tolerance of the prior, share of the median flow (>= 0).
    vascular_prior_min_valid : int or None
        The fewest predicted neighbours the prior compares a corner with (>= 2); None
        (the paper preset; 3 in the robust preset): half of ``vascular_prior_neighbours``,
        at least 2. A corner at a branch's end whose neighbourhood is mostly unpredicted
        otherwise keeps whatever its few pairs predict (``docs/ENGINE.md``, "Presets").
    vascular_track_contrast_px : float or None
        Not in the paper (None; 4.0 in the robust preset). The vascular corners are tracked
        through the contrasted frames on local-contrast-normalised copies of them
        (:func:`mrc.engine.window.local_contrast` at this Gaussian scale, pixels, > 0),
        the non-vascular corners and the live frames as before: LK assumes constant
        brightness, and the vessels' grey levels change while the contrast fills.
    vascular_training_neighbours : int or None
        Not in the paper (None, both presets). In each contrasted frame, a vascular
        corner's track that departs by more than ``vascular_training_px`` from the median
        track of this many nearest vascular corners (itself included) is replaced by that
        median before the model is learnt; the training flows then hold the replaced ones
        (:func:`mrc.engine.subspace.clean_vascular_training`).
    vascular_training_px : float
        Tolerance of that replacement, pixels (> 0).
    warp_sigma_px : float
        Spatial scale of the smooth dense displacement interpolated from the sparse vascular
        flows for mask mapping, pixels.
    warp_grid_step : int
        The dense displacement is computed on a grid of this step, then upsampled.
    mask_mapping : {"remap", "contour"}
        How the reference mask is mapped through that displacement
        (:class:`~mrc.engine.warp.MaskMapper`). ``"remap"`` (as before this field
        existed): every pixel near the mask is sampled backwards and thresholded.
        ``"contour"``: the boundary that sample draws (the level one half of the bilinear
        mask) is moved forwards and filled at the pixel centres; its cost grows with the
        boundary's length rather than the area, and it differs from ``"remap"`` by a few
        hundredths of a pixel along the boundary (the robust preset's). A single wild
        vascular flow stretches the vessel under it where the remap's backward sample
        sends it off the image (``docs/ENGINE.md``, "Presets"), which the robust
        preset's ``vascular_prior_min_valid`` prevents. The paper does not say how its
        mapping M is computed.
    fallback : bool
        Not in the paper. Degrade instead of giving up (see the module docstring, "Faithful
        first"): only where the paper's method would give no roadmap (a ModelError at
        learning, or a live frame lost for lack of predicted vascular corners), predict
        through the "floor" then the "affine" tier and mark the frame
        ``Prediction.low_confidence``. False: strict, the paper's behaviour. True in both
        presets; it never changes a frame the paper's model can predict.
    fallback_rho_floor : float or None
        Tier 1: the lower Pearson floor of the fallback pairs (default 0.5). None skips
        tier 1 (straight to the affine tier). A floor at or above ``rho_th`` adds no pair
        the paper would not select.
    fallback_max_pairs : int
        Tier 1: at most this many floor pairs per vascular corner, the highest rho first.
    fallback_ransac_px : float
        Tier 2: RANSAC reprojection threshold of the affine fit, pixels.
    fallback_global : bool
        Not in the paper (False; True in the robust preset). With ``fallback``: a live
        frame with fewer than ``min_tracked_nonvascular_fraction`` of its non-vascular
        corners tracked goes through the tiers (the pairs still tracked, floor, affine)
        instead of being lost, and a frame no earlier tier predicts gets tier 3,
        ``"global"``: one motion of the whole roadmap, a RANSAC similarity of the tracked
        non-vascular corners (3 or more), else the translation that phase correlation of
        the frame with the reference finds inside the field of view, else the median flow
        of the one or two corners tracked. Such a frame is ``low_confidence`` with
        ``fallback="global"``; it is lost only when nothing is tracked and the phase
        correlation finds no peak (a blank or pure-noise frame).
    fallback_global_min_response : float
        Tier 3: the smallest phase-correlation peak (``cv2.phaseCorrelate``'s response,
        in (0, 1]) taken as a match. Measured: 0.17-1.2 between frames of a run, 0.005-0.02
        against pure noise.

    References
    ----------
    .. [1] K. Yang et al., "Optical flow-based vascular respiratory motion compensation",
       Algorithms 1 and 2, Eqs. (1)-(6).

    Examples
    --------
    >>> cfg = MRCConfig.paper()
    >>> cfg.rho_th, cfg.gof, cfg.gof_sigma
    (0.9, True, 3.0)
    >>> cfg.replace(gof=False).gof
    False
    >>> cfg.fallback, cfg.fallback_rho_floor, cfg.replace(fallback=False).fallback
    (True, 0.5, False)
    """

    max_vascular_corners: int = 300
    max_nonvascular_corners: int = 500
    quality_level: float = 0.01
    min_distance: float = 5.0
    block_size: int = 5
    vessel_dilation_px: int = 2
    nonvascular_margin_px: int = 4
    fov_margin_px: int = 8
    min_vascular_corners: int = 5
    min_nonvascular_corners: int = 10
    lk_win_size: int = 21
    lk_max_level: int = 3
    lk_max_iter: int = 30
    lk_epsilon: float = 0.01
    fb_max_error: float | None = None
    fb_noise_scale: float | None = None
    fb_noise_max_px: float = 3.0
    lk_warm_start: bool = False
    lk_warm_max_level: int = 1
    lk_warm_retry: bool = True
    lk_warm_from_reference: bool = False
    lk_live_warm_start: bool = False
    lk_live_warm_max_level: int = 0
    lk_live_warm_min_tracked: float = 0.5
    rho_th: float = 0.9
    gof: bool = True
    gof_sigma: float = 3.0
    min_valid_vascular_fraction: float = 0.3
    min_tracked_nonvascular_fraction: float = 0.25
    locality_sigma_px: float | None = None
    model_through_origin: bool = False
    pair_model_2d: bool = False
    pair_model_ridge: float = 0.1
    pair_model_prior: str = "lines"
    max_beyond_range: float | None = None
    nonvascular_subspace_rank: int | None = None
    nonvascular_subspace_px: float = 2.0
    nonvascular_subspace_rel: float = 0.1
    vascular_prior_neighbours: int | None = None
    vascular_prior_px: float = 2.0
    vascular_prior_rel: float = 0.1
    vascular_prior_min_valid: int | None = None
    vascular_track_contrast_px: float | None = None
    vascular_training_neighbours: int | None = None
    vascular_training_px: float = 1.0
    warp_sigma_px: float = 24.0
    warp_grid_step: int = 8
    mask_mapping: str = "remap"
    fallback: bool = True
    fallback_rho_floor: float | None = 0.5
    fallback_max_pairs: int = 20
    fallback_ransac_px: float = 3.0
    fallback_global: bool = False
    fallback_global_min_response: float = 0.05

    def __post_init__(self) -> None:
        positive_int = (
            "max_vascular_corners",
            "max_nonvascular_corners",
            "block_size",
            "lk_win_size",
            "lk_max_iter",
            "min_vascular_corners",
            "min_nonvascular_corners",
            "warp_grid_step",
            "fallback_max_pairs",
        )
        for name in positive_int:
            value = getattr(self, name)
            if not isinstance(value, int) or isinstance(value, bool) or value < 1:
                raise InputError(f"MRCConfig.{name}: expected a positive int, got {value!r}")
        for name in (
            "vessel_dilation_px",
            "nonvascular_margin_px",
            "fov_margin_px",
            "lk_max_level",
            "lk_warm_max_level",
            "lk_live_warm_max_level",
        ):
            value = getattr(self, name)
            if not isinstance(value, int) or isinstance(value, bool) or value < 0:
                raise InputError(f"MRCConfig.{name}: expected an int >= 0, got {value!r}")
        if not 0.0 < self.quality_level < 1.0:
            raise InputError(
                f"MRCConfig.quality_level: expected 0 < q < 1, got {self.quality_level!r}"
            )
        if not -1.0 <= self.rho_th < 1.0:
            raise InputError(f"MRCConfig.rho_th: expected -1 <= rho_th < 1, got {self.rho_th!r}")
        if self.gof_sigma <= 0:
            raise InputError(f"MRCConfig.gof_sigma: expected > 0, got {self.gof_sigma!r}")
        self._check_optional_above("vascular_track_contrast_px", 0.0)
        if self.locality_sigma_px is not None and self.locality_sigma_px <= 0:
            raise InputError(
                f"MRCConfig.locality_sigma_px: expected None or > 0 pixels, got "
                f"{self.locality_sigma_px!r}"
            )
        for name in (
            "nonvascular_subspace_rank",
            "vascular_prior_neighbours",
            "vascular_training_neighbours",
            "vascular_prior_min_valid",
        ):
            value = getattr(self, name)
            least = 2 if name == "vascular_prior_min_valid" else 1
            if value is not None and (
                isinstance(value, bool) or not isinstance(value, int) or value < least
            ):
                what = "a positive int" if least == 1 else f"an int >= {least}"
                raise InputError(f"MRCConfig.{name}: expected None or {what}, got {value!r}")
        for name, lo_ok in (
            ("nonvascular_subspace_px", False),
            ("nonvascular_subspace_rel", True),
            ("vascular_prior_px", False),
            ("vascular_prior_rel", True),
            ("vascular_training_px", False),
        ):
            value = getattr(self, name)
            if (
                isinstance(value, bool)
                or not isinstance(value, (int, float))
                or not (value >= 0 if lo_ok else value > 0)
            ):
                bound = ">= 0" if lo_ok else "> 0"
                raise InputError(f"MRCConfig.{name}: expected a number {bound}, got {value!r}")
        if self.fb_max_error is not None and self.fb_max_error <= 0:
            raise InputError(
                f"MRCConfig.fb_max_error: expected None or > 0 pixels, got {self.fb_max_error!r}"
            )
        for name in (
            "min_valid_vascular_fraction",
            "min_tracked_nonvascular_fraction",
            "lk_live_warm_min_tracked",
        ):
            value = getattr(self, name)
            if not 0.0 <= value <= 1.0:
                raise InputError(f"MRCConfig.{name}: expected a fraction in [0, 1], got {value!r}")
        if self.min_distance <= 0 or self.lk_epsilon <= 0 or self.warp_sigma_px <= 0:
            raise InputError(
                "MRCConfig: min_distance, lk_epsilon and warp_sigma_px must be > 0, got "
                f"{self.min_distance!r}, {self.lk_epsilon!r}, {self.warp_sigma_px!r}"
            )
        ridge = self.pair_model_ridge
        if (
            isinstance(ridge, bool)
            or not isinstance(ridge, (int, float))
            or not 0.0 <= ridge < float("inf")
        ):
            raise InputError(
                f"MRCConfig.pair_model_ridge: expected a finite number >= 0, got {ridge!r}"
            )
        if self.mask_mapping not in MASK_MAPPINGS:
            raise InputError(
                f"MRCConfig.mask_mapping: expected one of {', '.join(map(repr, MASK_MAPPINGS))}, "
                f"got {self.mask_mapping!r}"
            )
        if self.pair_model_prior not in ("lines", "identity"):
            raise InputError(
                f"MRCConfig.pair_model_prior: expected 'lines' or 'identity', got "
                f"{self.pair_model_prior!r}"
            )
        self._check_optional_above("max_beyond_range", 1.0)
        self._check_optional_above("fb_noise_scale", 0.0)
        cap = self.fb_noise_max_px
        if isinstance(cap, bool) or not isinstance(cap, (int, float)) or not 0 < cap < float("inf"):
            raise InputError(f"MRCConfig.fb_noise_max_px: expected > 0 pixels, got {cap!r}")
        response = self.fallback_global_min_response
        if (
            isinstance(response, bool)
            or not isinstance(response, (int, float))
            or not 0.0 < response <= 1.0
        ):
            raise InputError(
                f"MRCConfig.fallback_global_min_response: expected 0 < r <= 1, got {response!r}"
            )
        for name in (
            "fallback",
            "fallback_global",
            "lk_warm_start",
            "lk_warm_retry",
            "lk_warm_from_reference",
            "lk_live_warm_start",
            "model_through_origin",
            "pair_model_2d",
        ):
            value = getattr(self, name)
            if not isinstance(value, bool):
                raise InputError(f"MRCConfig.{name}: expected True or False, got {value!r}")
        floor = self.fallback_rho_floor
        if floor is not None and (
            isinstance(floor, bool)
            or not isinstance(floor, (int, float))
            or not -1.0 <= floor < 1.0
        ):
            raise InputError(
                f"MRCConfig.fallback_rho_floor: expected None or -1 <= floor < 1, got {floor!r}"
            )
        ransac = self.fallback_ransac_px
        if isinstance(ransac, bool) or not isinstance(ransac, (int, float)) or not ransac > 0:
            raise InputError(f"MRCConfig.fallback_ransac_px: expected > 0 pixels, got {ransac!r}")
        if self.lk_win_size % 2 == 0:
            raise InputError(f"MRCConfig.lk_win_size: expected an odd size, got {self.lk_win_size}")

    def _check_optional_above(self, name: str, low: float) -> None:
        """Field ``name`` must be None or a finite number above ``low``."""
        value = getattr(self, name)
        if value is not None and (
            isinstance(value, bool)
            or not isinstance(value, (int, float))
            or not low < value < float("inf")
        ):
            raise InputError(
                f"MRCConfig.{name}: expected None or a finite number > {low:g}, got {value!r}"
            )

    @classmethod
    def paper(cls) -> MRCConfig:
        """The method as published (``--preset paper``).

        The dataclass's field defaults are the paper's, so ``MRCConfig()`` equals this;
        the default of the CLI, the app and the API is :meth:`default` (robust).
        """
        return cls()

    @classmethod
    def default(cls) -> MRCConfig:
        """The preset used when none is given: :data:`DEFAULT_PRESET` (``robust``)."""
        return PRESETS[DEFAULT_PRESET]()

    @classmethod
    def robust(cls) -> MRCConfig:
        """The paper's method plus named improvements (none of them in the paper).

        ``fb_max_error=1.0``: a forward-backward check drops tracks that do not return to
        their start within 1 pixel, removing gross LK failures before the model sees them.
        ``locality_sigma_px=30``: pair weights decay with the distance between the two
        corners (tuned at 512x512; double it at 1024x1024), so the tissue next to a vessel,
        which shares its mix of breathing modes, dominates the prediction. The gains are
        measured by ``benchmarks/bench_accuracy.py`` and listed in ``docs/RESULTS.md``.
        ``lk_warm_start=True`` with ``lk_warm_max_level=0`` and
        ``lk_warm_from_reference=True``: each contrasted frame is tracked from its
        neighbour's tracks (the reference's own positions for the two frames next to it)
        on the base image only, the failures again from scratch, which shortens learning
        (``benchmarks/bench_engine.py --preset robust``); with the shorter locality it also
        lowered the worst frames (``docs/ENGINE.md``, "Presets").
        ``lk_live_warm_start=True``: each live frame's tracking starts from the previous
        live frame's tracks (the base image only, ``lk_live_warm_max_level=0``; the whole
        frame again from scratch after a sudden jump), still measured from the reference;
        ``predict`` then depends on the order of the frames. ``vascular_prior_neighbours=16``:
        a vascular flow far from its neighbours' median is replaced by it. These two cut
        the worst frames (breaths deeper than the contrasted ones, where a track started
        from scratch locks onto a static edge), measured with
        ``benchmarks/bench_worst_frames.py`` in ``docs/ENGINE.md``. The motion-subspace
        check (``nonvascular_subspace_rank``) is left out: a bulk shift of the patient is
        not in the contrasted frames' motion, and the check then drops the right tracks.
        ``vascular_track_contrast_px=4.0``: the vascular corners are tracked through the
        contrasted frames on local-contrast-normalised copies, so the contrast filling and
        washing out of the vessel does not bend their training tracks (Lucas-Kanade assumes
        constant brightness). On held-out phantoms it lowered the mean / 95th-percentile MD
        from 0.153 / 0.337 to 0.142 / 0.311 mm (``benchmarks/bench_worst_frames.py``,
        ``docs/ENGINE.md``, "Presets"). ``vascular_prior_min_valid=3``: the prior also
        reaches a corner with only 3 of its 16 neighbours predicted (a branch's end, whose
        few pairs can predict a wild flow). ``mask_mapping="contour"``: the mask's sub-pixel
        boundary is moved and filled instead of every pixel of its box sampled, so a
        1024x1024 frame maps in 1.7x the 512x512 time instead of 2.1-2.3x, and the
        held-out mean MD is 0.141 instead of 0.142 mm (``docs/ENGINE.md``, "Presets").
        ``fb_noise_scale=10`` (cap ``fb_noise_max_px=3``): the forward-backward threshold is
        ten times the run's tracking noise when that passes 1 px; the phantoms measure
        0.004-0.006 px (1 px kept), the shared RCA cine 0.016-0.095 px (1 px kept), the
        12-frame XA catheter cine 0.48 px (3 px). ``fallback_global=True``: a live frame
        with too few tracked non-vascular corners goes through the fallback tiers, the
        last one a global motion, and is lost only when nothing predicts it
        (``docs/ENGINE.md``, "Fallback tiers").
        """
        return cls(
            fb_max_error=1.0,
            locality_sigma_px=30.0,
            lk_warm_start=True,
            lk_warm_max_level=0,
            lk_warm_from_reference=True,
            lk_live_warm_start=True,
            vascular_prior_neighbours=16,
            vascular_track_contrast_px=4.0,
            vascular_prior_min_valid=3,
            mask_mapping="contour",
            fb_noise_scale=10.0,
            fallback_global=True,
        )

    @classmethod
    def preset(cls, name: str) -> MRCConfig:
        """Return a named preset (``"paper"`` or ``"robust"``)."""
        try:
            return PRESETS[name]()
        except KeyError:
            raise InputError(
                f"unknown preset {name!r}: expected one of {', '.join(sorted(PRESETS))}"
            ) from None

    def replace(self, **changes: Any) -> MRCConfig:
        """Return a copy with some fields changed (validated again)."""
        unknown = set(changes) - {f.name for f in dataclasses.fields(self)}
        if unknown:
            raise InputError(f"MRCConfig has no parameter(s) {', '.join(sorted(unknown))}")
        return dataclasses.replace(self, **changes)

    def to_dict(self) -> dict[str, Any]:
        """Plain dictionary of every parameter (for logs and recordings)."""
        return dataclasses.asdict(self)


PRESETS = {"paper": MRCConfig.paper, "robust": MRCConfig.robust}

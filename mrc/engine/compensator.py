"""MRC end to end: learn on the contrasted frames, predict the roadmap of live frames.

Convention: points are ``(x, y)`` pixels, origin top-left; flows go reference -> frame.
"""

from __future__ import annotations

import logging
import time
from collections.abc import Callable
from dataclasses import dataclass, field

import cv2
import numpy as np

from mrc.config import MRCConfig
from mrc.engine._blas import single_threaded_blas
from mrc.engine.checks import (
    FitInputs,
    check_fit_inputs,
    check_live_frame,
    check_nonvascular_flow,
    check_stack,
    check_vessel_mask,
)
from mrc.engine.corners import CornerSet, detect_corners
from mrc.engine.model import MotionModel, fit_motion_model
from mrc.engine.predict import (
    VascularFlowPrediction,
    predict_vascular_flow,
    too_far_beyond,
    too_few_predicted,
    too_few_tracked,
)
from mrc.engine.subspace import (
    MotionSubspace,
    TrainingRange,
    VascularNeighbours,
    clean_vascular_training,
)
from mrc.engine.tracking import (
    PointTracker,
    ReferenceTracker,
    TrackResult,
    fb_threshold_of_run,
    track_contrasted,
    track_live,
)
from mrc.engine.warp import MaskMapper
from mrc.engine.window import IntensityWindow, local_contrast_frames
from mrc.errors import ModelError

__all__ = [
    "Compensator",
    "FitInputs",
    "IntensityWindow",
    "LiveCornerTracking",
    "Prediction",
    "StageTimings",
    "TrainingResult",
    "check_fit_inputs",
    "check_stack",
    "check_vessel_mask",
]

log = logging.getLogger("mrc")


@dataclass(frozen=True)
class StageTimings:
    """Wall time of each stage of one prediction, milliseconds."""

    track_ms: float
    predict_ms: float
    gof_ms: float
    warp_ms: float
    total_ms: float


@dataclass(frozen=True)
class Prediction:
    """The roadmap of one live frame and everything that produced it.

    Attributes
    ----------
    mask : ndarray, shape (H, W), bool
        Predicted roadmap; all False when ``lost``.
    vascular_points : ndarray, shape (N_v, 2), float32
        Predicted positions of the vascular corners (NaN where not predicted).
    vascular_flow : ndarray, shape (N_v, 2), float32
        Predicted flows (NaN where not predicted).
    vascular_valid : ndarray, shape (N_v,), bool
    nonvascular_points : ndarray, shape (N_n, 2), float32
        Tracked positions of the non-vascular corners.
    nonvascular_flow : ndarray, shape (N_n, 2), float32
    nonvascular_tracked : ndarray, shape (N_n,), bool
    failed_points : ndarray, shape (F, 2), float32
        Reference positions of the non-vascular corners that failed tracking.
    gof_rejected_pairs : ndarray, shape (R, 2), int32
        ``(vascular index, non-vascular index)`` of the pairs removed by GOF.
    gof_rejected_points : ndarray, shape (R, 2), float32
        Where each rejected pair predicted its vascular corner.
    n_inlier_pairs : int
    gof_rejection_rate : float
        Rejected / (rejected + inliers); 0 without GOF.
    mean_displacement : float
        Mean norm of the valid vascular flows, pixels (NaN when none).
    timings : StageTimings
    lost : bool
        True when tracking is too poor for any roadmap (the mask is empty).
    lost_reason : str
    low_confidence : bool
        Not in the paper. True when the roadmap came through a fallback tier (the paper's
        method gave no answer for this frame): usable, but not the paper's prediction.
        Never True on a lost frame.
    fallback : {"", "floor", "affine", "global"}
        The deepest fallback tier used: ``""`` the paper's method, ``"floor"`` pairs
        above ``fallback_rho_floor`` (tier 1), ``"affine"`` a RANSAC affine fit of the
        non-vascular flows (tier 2), ``"global"`` one similarity or translation of the
        whole roadmap (tier 3, ``fallback_global``). See :class:`~mrc.config.MRCConfig`.
    confidence_reason : str
        Why the frame is low-confidence (which tier and why); "" otherwise.
    pair_spread_px : ndarray, shape (N_v,), float32
        Not in the paper. Weighted standard deviation ``sqrt(var_x + var_y)`` of the
        per-pair predictions of each vascular corner over the pairs its prediction used
        (after tracking and GOF, with the renormalised weights of Eq. 7; floor pairs for a
        corner filled by the floor tier), pixels; NaN where no pair predicted the corner
        (unmodelled, affine-filled, lost pairs) and everywhere for methods without pairs
        (the baselines). Read by :mod:`mrc.confidence`. None when constructing means all
        NaN.
    library_frame : int
        Not in the paper. For the cardiac-gated method (:mod:`mrc.engine.gated`): the
        position among the contrasted frames of the library roadmap this frame was given;
        -1 for every other method.
    """

    mask: np.ndarray
    vascular_points: np.ndarray
    vascular_flow: np.ndarray
    vascular_valid: np.ndarray
    nonvascular_points: np.ndarray
    nonvascular_flow: np.ndarray
    nonvascular_tracked: np.ndarray
    failed_points: np.ndarray
    gof_rejected_pairs: np.ndarray
    gof_rejected_points: np.ndarray
    n_inlier_pairs: int
    gof_rejection_rate: float
    mean_displacement: float
    timings: StageTimings
    lost: bool = False
    lost_reason: str = ""
    low_confidence: bool = False
    fallback: str = ""
    confidence_reason: str = ""
    pair_spread_px: np.ndarray | None = None
    library_frame: int = -1

    def __post_init__(self) -> None:
        if self.pair_spread_px is None:
            n = len(self.vascular_valid)
            object.__setattr__(self, "pair_spread_px", np.full(n, np.nan, np.float32))


@dataclass(frozen=True)
class TrainingResult:
    """Tracking of the contrasted frames used to learn the model.

    Attributes
    ----------
    vascular_flows : ndarray, shape (k, N_v, 2), float32
    nonvascular_flows : ndarray, shape (k, N_n, 2), float32
    vascular_tracked : ndarray, shape (k, N_v), bool
    nonvascular_tracked : ndarray, shape (k, N_n), bool
    pairs_per_vascular : ndarray, shape (N_v,), int
        Selected pairs of each vascular corner (0: unmodelled).
    track_s, fit_s : float
        Time spent tracking the contrasted frames and fitting the model.
    """

    vascular_flows: np.ndarray
    nonvascular_flows: np.ndarray
    vascular_tracked: np.ndarray
    nonvascular_tracked: np.ndarray
    pairs_per_vascular: np.ndarray
    track_s: float
    fit_s: float

    @classmethod
    def from_tracks(
        cls,
        flows: np.ndarray,
        tracked: np.ndarray,
        n_vascular: int,
        model: MotionModel,
        *,
        track_s: float,
        fit_s: float,
    ) -> TrainingResult:
        """Split tracks ``(k, N_v + N_n, 2)`` / ``(k, N_v + N_n)``, vascular corners first."""
        return cls(
            vascular_flows=flows[:, :n_vascular],
            nonvascular_flows=flows[:, n_vascular:],
            vascular_tracked=tracked[:, :n_vascular],
            nonvascular_tracked=tracked[:, n_vascular:],
            pairs_per_vascular=model.pairs_per_vascular,
            track_s=track_s,
            fit_s=fit_s,
        )


@dataclass
class _Outcome:
    """What the loss policy and the fallback tiers made of one live frame."""

    flow_v: np.ndarray
    valid: np.ndarray
    spread: np.ndarray
    tier: str = ""
    why: list[str] = field(default_factory=list)
    lost_reason: str = ""
    extra_inlier: int = 0
    extra_rejected: tuple[np.ndarray, np.ndarray] | None = None
    failed: bool = False


class LiveCornerTracking:
    """``predict`` of the methods that track their non-vascular corners into a live frame.

    MRC, GPR and the dense ablation (through MRC): the frame is checked against the
    reference size and windowed, the reference's non-vascular corners are tracked into it,
    and ``predict_from_flow(flow, tracked, track_ms=..., t_start=...)`` makes the roadmap.
    A subclass provides ``window``, ``reference_mask``, ``nonvascular_corners``, the
    tracker ``_tracker`` and ``predict_from_flow``.

    With ``config.lk_live_warm_start`` (not in the paper; on in the robust preset, the
    default; the tracker's ``live_warm_max_level``) the tracks of the last predicted frame
    are kept as state and the next frame's tracking starts from them
    (:func:`~mrc.engine.tracking.track_live`):
    ``predict`` then depends on the order of the frames it is given (predict them in
    acquisition order). The first frame, a frame after a lost one and a frame after
    :meth:`reset_live_tracking` start cold. Without the option ``predict`` keeps no state.
    """

    window: IntensityWindow
    reference_mask: np.ndarray
    nonvascular_corners: np.ndarray
    _tracker: PointTracker
    predict_from_flow: Callable[..., Prediction]
    _live_previous: TrackResult | None = None
    #: Whether ``predict_from_flow`` takes the windowed live frame (``frame8=``).
    _uses_live_image = False

    def predict(self, frame: np.ndarray) -> Prediction:
        """Roadmap of a live frame ``(H, W)``, the dtype family of the contrasted frames."""
        t0 = time.perf_counter()
        frame8 = check_live_frame(frame, self.reference_mask.shape, self.window)
        warm = getattr(self._tracker, "live_warm_max_level", None) is not None
        res = track_live(
            self._tracker, frame8, self.nonvascular_corners, self._live_previous if warm else None
        )
        t1 = time.perf_counter()
        image = {"frame8": frame8} if self._uses_live_image else {}
        pred = self.predict_from_flow(
            res.flow, res.tracked, track_ms=(t1 - t0) * 1e3, t_start=t0, **image
        )
        if warm:
            self._live_previous = None if pred.lost else res
        return pred

    def reset_live_tracking(self) -> None:
        """Forget the previous live frame: the next :meth:`predict` tracks it cold.

        Only matters with ``config.lk_live_warm_start`` (e.g. before jumping to a frame
        that does not follow the last one predicted).
        """
        self._live_previous = None


class Compensator(LiveCornerTracking):
    """The MRC method: a model learnt on contrasted frames that maps the roadmap.

    Use :meth:`fit`; the constructor is internal. :meth:`predict` (Algorithm 2) tracks
    the non-vascular corners into the live frame, then :meth:`predict_from_flow`.

    Examples
    --------
    >>> from mrc.phantom import make_phantom
    >>> ph = make_phantom(seed=0, n_frames=24, n_contrast=10)
    >>> comp = Compensator.fit(ph.frames[:10], ph.reference, ph.reference_mask)
    >>> pred = comp.predict(ph.frames[20])
    >>> pred.mask.shape == ph.frames.shape[1:], pred.lost
    (True, False)
    """

    method_name = "mrc"
    _uses_live_image = True

    def __init__(
        self,
        *,
        config: MRCConfig,
        reference_frame: np.ndarray,
        reference_mask: np.ndarray,
        window: IntensityWindow,
        vascular_corners: np.ndarray,
        nonvascular_corners: np.ndarray,
        model: MotionModel,
        training: TrainingResult,
        tracker: PointTracker,
        fov_mask: np.ndarray | None,
    ) -> None:
        self.config = config
        self.reference_frame = reference_frame
        self.reference_mask = reference_mask
        self.window = window
        self.vascular_corners = vascular_corners
        self.nonvascular_corners = nonvascular_corners
        self.model = model
        self.training = training
        self.fov_mask = fov_mask
        self._tracker = tracker
        self._modelled = model.pairs_per_vascular > 0
        self._floor = model.floor if config.fallback else None
        self._global = (
            _GlobalRegistration(reference_frame, fov_mask, config)
            if config.fallback and config.fallback_global
            else None
        )
        self._floor_covered = (
            self._modelled
            if self._floor is None
            else self._modelled | (self._floor.pairs_per_vascular > 0)
        )
        self._mapper = MaskMapper(
            reference_mask,
            sigma_px=config.warp_sigma_px,
            step=config.warp_grid_step,
            method=config.mask_mapping,
        )
        self._subspace = (
            None
            if config.nonvascular_subspace_rank is None
            else MotionSubspace.fit(
                training.nonvascular_flows,
                training.nonvascular_tracked,
                rank=config.nonvascular_subspace_rank,
                px=config.nonvascular_subspace_px,
                rel=config.nonvascular_subspace_rel,
            )
        )
        self._range = (
            None
            if config.max_beyond_range is None
            else TrainingRange.fit(training.nonvascular_flows, training.nonvascular_tracked)
        )
        self._vascular_prior = (
            None
            if config.vascular_prior_neighbours is None
            else VascularNeighbours.of(
                vascular_corners,
                k=config.vascular_prior_neighbours,
                px=config.vascular_prior_px,
                rel=config.vascular_prior_rel,
                min_valid=config.vascular_prior_min_valid,
            )
        )

    @property
    def learning_time_s(self) -> float:
        """Tracking of the contrasted frames plus model fitting, seconds."""
        return self.training.track_s + self.training.fit_s

    @property
    def fb_threshold_px(self) -> float | None:
        """The forward-backward threshold the tracking uses, pixels (None: no check).

        ``config.fb_max_error``, or the run's own with ``config.fb_noise_scale``
        (:func:`~mrc.engine.tracking.fb_threshold_of_run`).
        """
        return self._tracker.config.fb_max_error

    @property
    def unmodelled(self) -> np.ndarray:
        """Vascular corners with no correlated non-vascular corner (never predicted)."""
        return self.model.unmodelled

    @property
    def model_fallback(self) -> str:
        """``""`` for the paper's model; ``"floor"`` or ``"affine"`` for a fallback model."""
        return self.model.fallback

    @property
    def model_note(self) -> str:
        """Why the model fell back (``""`` for the paper's model)."""
        return self.model.note

    @classmethod
    def fit(
        cls,
        contrast_frames: np.ndarray,
        reference: int,
        mask: np.ndarray,
        config: MRCConfig | None = None,
        *,
        fov_mask: np.ndarray | None = None,
        window: IntensityWindow | None = None,
    ) -> Compensator:
        """Learn the motion-related model on the contrasted frames (Algorithm 1).

        Parameters
        ----------
        contrast_frames : ndarray, shape (k, H, W)
            The contrasted frames I_1..I_k (uint8, uint16 or float).
        reference : int
            Index of the reference frame I_r in ``contrast_frames``.
        mask : ndarray, shape (H, W), bool
            Vessel mask M_r of the reference frame.
        config : MRCConfig, optional
            Defaults to :meth:`MRCConfig.paper`.
        fov_mask : ndarray, shape (H, W), bool, optional
            Field of view (collimator); no corner is taken outside it.
        window : IntensityWindow, optional
            Grey-level window to 8 bits; by default the range of ``contrast_frames``.

        Returns
        -------
        Compensator

        Raises
        ------
        InputError, NotEnoughCornersError
        ModelError
            Only with ``config.fallback=False`` (strict): no pair passes ``rho_th``. With
            the fallback on, learning falls back to the "floor" or "affine" tier instead
            (``model_fallback``, logged as a warning) and every roadmap is low-confidence.

        References
        ----------
        .. [1] Yang et al., Sec. III-B and III-C, Algorithm 1.
        """
        inputs = check_fit_inputs(contrast_frames, reference, mask, config, fov_mask, window)
        with single_threaded_blas():
            return cls._fit(inputs)

    @classmethod
    def _fit(cls, inputs: FitInputs) -> Compensator:
        """:meth:`fit` on checked inputs."""
        config = inputs.config
        t0 = time.perf_counter()
        corners = detect_corners(inputs.reference8, inputs.mask, config, fov_mask=inputs.fov_mask)
        fb_threshold, fb_noise = fb_threshold_of_run(
            inputs.reference8, inputs.frames8, inputs.reference, corners.nonvascular, config
        )
        if fb_threshold != config.fb_max_error:
            # Not in the paper (config.fb_noise_scale): the tracker checks the run's own
            # threshold; self.config stays the one given.
            log.info(
                "forward-backward threshold %.2f px (tracking noise %.3f px)",
                fb_threshold,
                fb_noise,
            )
        tracker = ReferenceTracker(
            inputs.reference8,
            config
            if fb_threshold == config.fb_max_error
            else config.replace(fb_max_error=fb_threshold),
        )
        if config.vascular_track_contrast_px is None:
            flows, tracked = track_contrasted(
                tracker,
                inputs.frames8,
                inputs.reference,
                np.concatenate([corners.vascular, corners.nonvascular]),
            )
        else:
            # Not in the paper (config.vascular_track_contrast_px): the vascular corners on
            # local-contrast copies of the contrasted frames. LK tracks each point on its
            # own, so the non-vascular tracks are those of the joint call.
            flows, tracked = _track_split(tracker, inputs.frames8, inputs.reference, corners)
        if config.vascular_training_neighbours is not None:
            # Not in the paper (config.vascular_training_neighbours).
            nv = len(corners.vascular)
            flows = flows.copy()
            flows[:, :nv], _ = clean_vascular_training(
                corners.vascular,
                flows[:, :nv],
                tracked[:, :nv],
                k=config.vascular_training_neighbours,
                px=config.vascular_training_px,
            )
        t1 = time.perf_counter()
        model, paper_error = _learn_model(flows, tracked, corners, config)
        t2 = time.perf_counter()
        _warn_about_model(model, paper_error, config)
        return cls(
            config=config,
            reference_frame=inputs.reference8,
            reference_mask=inputs.mask,
            window=inputs.window,
            vascular_corners=corners.vascular,
            nonvascular_corners=corners.nonvascular,
            model=model,
            training=TrainingResult.from_tracks(
                flows, tracked, len(corners.vascular), model, track_s=t1 - t0, fit_s=t2 - t1
            ),
            tracker=tracker,
            fov_mask=inputs.fov_mask,
        )

    def predict_from_flow(
        self,
        nonvascular_flow: np.ndarray,
        nonvascular_tracked: np.ndarray | None = None,
        *,
        track_ms: float = 0.0,
        t_start: float | None = None,
        frame8: np.ndarray | None = None,
        map_mask: bool = True,
    ) -> Prediction:
        """Predict the roadmap from given non-vascular flows (no image tracking).

        Parameters
        ----------
        nonvascular_flow : ndarray, shape (N_n, 2)
            Flows of the non-vascular corners, reference -> live frame.
        nonvascular_tracked : ndarray, shape (N_n,), bool, optional
            Tracking status (all tracked when omitted).
        track_ms : float, keyword-only
            Time already spent tracking this frame, milliseconds.
        t_start : float, keyword-only, optional
            ``time.perf_counter()`` when the frame's tracking started (``total_ms`` then
            counts from there); by default ``total_ms`` is this call plus ``track_ms``.
        frame8 : ndarray, shape (H, W), uint8, keyword-only, optional
            The windowed live frame (:meth:`predict` passes it): the global tier's phase
            correlation needs it; without it that tier uses the tracked corners only.
        map_mask : bool, keyword-only
            Map the reference mask (default). False leaves ``mask`` empty and skips the
            mapping, for a caller that needs the vascular flows only (the gated method).

        Returns
        -------
        Prediction

        Notes
        -----
        Faithful first (not in the paper, ``config.fallback``): the paper's prediction is
        made first and returned unchanged whenever it is a roadmap. Only when fewer than
        ``min_valid_vascular_fraction`` of the modelled vascular corners get a prediction
        (the paper would report the frame lost) are the missing corners filled, first from
        the floor pairs (tier 1, ``"floor"``), then, if still too few, by a RANSAC affine fit
        of the tracked non-vascular corners (tier 2, ``"affine"``); the result is marked
        ``low_confidence`` with the tier and the reason. Too few tracked non-vascular
        corners is still ``lost``, except with ``config.fallback_global``: such a frame
        goes through the same tiers, and a frame no tier predicts gets one global motion
        (tier 3, ``"global"``, :meth:`_fill_from_global`); it is lost only when that fails
        too.
        """
        includes_tracking = t_start is not None
        t_start = time.perf_counter() if t_start is None else t_start
        flow_n, tracked = check_nonvascular_flow(
            nonvascular_flow, nonvascular_tracked, len(self.nonvascular_corners)
        )
        if self._subspace is not None:
            # Not in the paper (config.nonvascular_subspace_rank): drop the tracks that
            # do not move as the contrasted frames' motion fields allow.
            tracked = tracked & self._subspace.consistent(flow_n, tracked)
        tp = time.perf_counter()
        cfg = self.config
        paper = predict_vascular_flow(
            self.model, flow_n, tracked, gof=cfg.gof, n_sigma=cfg.gof_sigma
        )
        out = self._judge(flow_n, tracked, paper, frame8)
        if self._vascular_prior is not None and not out.lost_reason:
            # Not in the paper (config.vascular_prior_neighbours).
            out.flow_v = self._vascular_prior.apply(out.flow_v, out.valid)
        t_warp = time.perf_counter()
        lost = bool(out.lost_reason)
        mask = (
            np.zeros_like(self.reference_mask)
            if lost or not map_mask
            else self._mapper(self.vascular_corners, out.flow_v)
        )
        t_end = time.perf_counter()
        timings = StageTimings(
            track_ms=track_ms,
            predict_ms=(t_warp - tp) * 1e3 - paper.gof_ms,
            gof_ms=paper.gof_ms,
            warp_ms=(t_end - t_warp) * 1e3,
            total_ms=(t_end - t_start) * 1e3 + (0.0 if includes_tracking else track_ms),
        )
        return self._assemble(flow_n, tracked, paper, out, mask, timings)

    def _judge(
        self,
        flow_n: np.ndarray,
        tracked: np.ndarray,
        paper: VascularFlowPrediction,
        frame8: np.ndarray | None = None,
    ) -> _Outcome:
        """The loss policy: the paper's prediction, degraded or lost, and why.

        A fallback model (learning found no paper pair) makes every frame low-confidence;
        otherwise only the frames the paper's model cannot predict go through the tiers
        (with ``fallback_global``, also those with too few tracked non-vascular corners).
        """
        model, cfg = self.model, self.config
        out = _Outcome(
            paper.flow,
            paper.valid,
            paper.spread,
            tier=model.fallback,
            why=[model.note] if model.fallback else [],
        )
        thin = too_few_tracked(cfg, tracked)
        if thin and self._global is None:
            out.lost_reason = thin
            return out
        if self._range is not None:
            # Not in the paper (config.max_beyond_range): lost rather than extrapolated.
            out.lost_reason = too_far_beyond(cfg, self._range.ratio(flow_n, tracked))
            if out.lost_reason:
                return out
        reason = too_few_predicted(cfg, paper.valid[self._modelled])
        if reason and not cfg.fallback:
            out.lost_reason = reason
        elif reason or thin:
            # Not in the paper (config.fallback_global for a thin frame): through the tiers.
            out.why.extend(r for r in (thin, "" if model.fallback == "affine" else reason) if r)
            self._degrade(flow_n, tracked, out, frame8)
            out.lost_reason = "; ".join(out.why) if out.failed else ""
        return out

    def _assemble(
        self,
        flow_n: np.ndarray,
        tracked: np.ndarray,
        paper: VascularFlowPrediction,
        out: _Outcome,
        mask: np.ndarray,
        timings: StageTimings,
    ) -> Prediction:
        """The :class:`Prediction` of one frame, with the GOF-rejected pairs of every tier."""
        rej_pairs, rej_points = self._rejected_pairs(paper, out)
        n_rej, n_in = len(rej_pairs), int(paper.inlier.sum()) + out.extra_inlier
        lost = bool(out.lost_reason)
        low_confidence = bool(out.tier) and not lost
        confidence_reason = f"fallback {out.tier}: {'; '.join(out.why)}" if low_confidence else ""
        if low_confidence:
            log.debug("low-confidence roadmap: %s", confidence_reason)
        flow_v, valid = out.flow_v, out.valid
        norms = np.linalg.norm(flow_v[valid], axis=1)
        flow_n32 = flow_n.astype(np.float32)
        return Prediction(
            mask=mask,
            vascular_points=(self.vascular_corners + flow_v).astype(np.float32),
            vascular_flow=flow_v.astype(np.float32),
            vascular_valid=valid,
            nonvascular_points=(self.nonvascular_corners + flow_n32).astype(np.float32),
            nonvascular_flow=flow_n32,
            nonvascular_tracked=tracked,
            failed_points=self.nonvascular_corners[~tracked],
            gof_rejected_pairs=rej_pairs.astype(np.int32),
            gof_rejected_points=rej_points.astype(np.float32),
            n_inlier_pairs=n_in,
            gof_rejection_rate=n_rej / (n_rej + n_in) if (n_rej + n_in) else 0.0,
            mean_displacement=float(norms.mean()) if norms.size else float("nan"),
            timings=timings,
            lost=lost,
            lost_reason=out.lost_reason,
            low_confidence=low_confidence,
            fallback=out.tier if low_confidence else "",
            confidence_reason=confidence_reason,
            pair_spread_px=np.where(valid, out.spread, np.nan).astype(np.float32),
        )

    def _rejected_pairs(
        self, paper: VascularFlowPrediction, out: _Outcome
    ) -> tuple[np.ndarray, np.ndarray]:
        """GOF-rejected pairs ``(R, 2)`` (vascular, non-vascular) and where they predicted.

        The paper model's rejected pairs, then the floor pairs rejected for a filled corner.
        """
        model = self.model
        rejected = np.flatnonzero(paper.rejected)
        pairs = np.stack([model.pair_vascular[rejected], model.pair_nonvascular[rejected]], axis=1)
        points = (
            self.vascular_corners[model.pair_vascular[rejected]] + paper.pair_predictions[rejected]
        )
        if out.extra_rejected is None:
            return pairs, points
        extra_pairs, extra_points = out.extra_rejected
        return np.concatenate([pairs, extra_pairs]), np.concatenate([points, extra_points])

    def _degrade(
        self,
        flow_n: np.ndarray,
        tracked: np.ndarray,
        out: _Outcome,
        frame8: np.ndarray | None = None,
    ) -> None:
        """Fill the vascular corners the paper's model cannot predict, tier by tier.

        Tier 1 (when a floor selection exists) takes the floor pairs; tier 2, when the
        corners covered are still under ``min_valid_vascular_fraction``, the affine fit;
        tier 3 (``fallback_global``), when that fails, one global motion.
        ``out`` is updated in place; ``out.failed`` when no tier gives a roadmap.
        """
        cfg = self.config
        if self._floor is not None:
            n_filled = self._fill_from_floor(flow_n, tracked, out)
            out.tier = "floor"
            out.why.append(
                f"{n_filled} vascular corners predicted from pairs with rho > "
                f"fallback_rho_floor={cfg.fallback_rho_floor:g}"
                if n_filled
                else f"no pair with rho > fallback_rho_floor={cfg.fallback_rho_floor:g} "
                "could predict a missing corner"
            )
            covered = self._floor_covered
            frac = float(out.valid[covered].mean()) if covered.any() else 0.0
            if frac >= cfg.min_valid_vascular_fraction:
                return
        affine = self._fill_from_affine(flow_n, tracked, out.flow_v, out.valid)
        if not isinstance(affine, str):
            out.flow_v, out.valid, note = affine
            out.tier = "affine"
            out.why.append(note)
            return
        out.why.append(f"affine fallback failed: {affine}")
        if self._global is None:
            out.failed = True
            return
        found = self._global.fill(
            self.nonvascular_corners,
            flow_n,
            tracked,
            self.vascular_corners,
            out.flow_v,
            out.valid,
            frame8,
        )
        if isinstance(found, str):
            out.why.append(f"global fallback failed: {found}")
            out.failed = True
        else:
            out.flow_v, out.valid, note = found
            out.tier = "global"
            out.why.append(note)

    def _fill_from_floor(self, flow_n: np.ndarray, tracked: np.ndarray, out: _Outcome) -> int:
        """Tier 1: predict the corners without a paper prediction from the floor pairs.

        The floor pairs go through the same Algorithm 2 (tracked pairs, GOF when on,
        weighted mean); corners the paper's model predicts keep its prediction. ``out``
        gains the filled flows, the floor pairs used for them (``extra_inlier``) and the
        GOF-rejected floor pairs of the filled corners with where they predicted them
        (``extra_rejected``, shapes (R, 2) int and (R, 2) float64).

        Returns
        -------
        int
            Vascular corners filled.
        """
        fm = self._floor
        assert fm is not None
        cfg = self.config
        floor = predict_vascular_flow(fm, flow_n, tracked, gof=cfg.gof, n_sigma=cfg.gof_sigma)
        fill = floor.valid & ~out.valid
        out.flow_v = np.where(fill[:, None], floor.flow, out.flow_v)
        out.spread = np.where(fill, floor.spread, out.spread)
        out.valid = out.valid | fill
        of_filled = fill[fm.pair_vascular]
        rej = np.flatnonzero(floor.rejected & of_filled)
        out.extra_rejected = (
            np.stack([fm.pair_vascular[rej], fm.pair_nonvascular[rej]], axis=1),
            self.vascular_corners[fm.pair_vascular[rej]] + floor.pair_predictions[rej],
        )
        out.extra_inlier = int((floor.inlier & of_filled).sum())
        return int(fill.sum())

    def _fill_from_affine(
        self,
        flow_n: np.ndarray,
        tracked: np.ndarray,
        flow_v: np.ndarray,
        valid: np.ndarray,
    ) -> tuple[np.ndarray, np.ndarray, str] | str:
        """Tier 2: predict the corners still without a prediction by a robust affine fit.

        The affine map reference -> frame is fitted by RANSAC (threshold
        ``fallback_ransac_px``, then refined on the inliers) to the tracked non-vascular
        corners and applied to the vascular corners.

        Returns
        -------
        (flow_v, valid, note) or str
            The filled flows (N_v, 2), their validity (all True) and a note; or why the fit
            failed.
        """
        ok = tracked & np.isfinite(flow_n).all(axis=1)
        n_ok = int(ok.sum())
        if n_ok < 3:
            return f"only {n_ok} tracked non-vascular corners (need 3)"
        src = self.nonvascular_corners[ok].astype(np.float32)
        dst = (src + flow_n[ok]).astype(np.float32)
        affine, inliers = _ransac(cv2.estimateAffine2D, src, dst, self.config.fallback_ransac_px)
        n_in = 0 if inliers is None else int(np.count_nonzero(inliers))
        if affine is None or n_in < 3 or not np.isfinite(affine).all():
            return f"RANSAC found no affine map ({n_in} inliers of {n_ok} corners)"
        pts = self.vascular_corners.astype(np.float64)
        moved = pts @ affine[:, :2].T + affine[:, 2]
        fill = ~valid
        flow_v = np.where(fill[:, None], moved - pts, flow_v)
        note = (
            f"{int(fill.sum())} vascular corners predicted by an affine fit of "
            f"{n_in} of {n_ok} tracked non-vascular corners (RANSAC "
            f"{self.config.fallback_ransac_px:g} px)"
        )
        return flow_v, np.ones_like(valid), note


class _GlobalRegistration:
    """Tier 3 (``config.fallback_global``): one motion of the whole roadmap.

    Built once on the windowed reference: the phase correlation works on the field of
    view's inner box (eroded by ``fov_margin_px``, the outside set to the mean), mean
    removed, under a Hann window, so the static collimator edge does not pull the peak to
    zero shift.
    """

    def __init__(self, reference8: np.ndarray, fov_mask: np.ndarray | None, config: MRCConfig):
        self.config = config
        inner = np.ones(reference8.shape, bool) if fov_mask is None else fov_mask
        r = int(config.fov_margin_px)
        if r and fov_mask is not None:
            disk = cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (2 * r + 1, 2 * r + 1))
            inner = cv2.erode(inner.astype(np.uint8), disk).astype(bool)
        ys, xs = np.nonzero(inner)
        self._box: tuple[slice, slice] | None = None
        if ys.size < 64 * 64:
            return
        self._box = (slice(ys.min(), ys.max() + 1), slice(xs.min(), xs.max() + 1))
        self._inside = inner[self._box]
        h, w = self._inside.shape
        self._hann = cv2.createHanningWindow((w, h), cv2.CV_32F)
        self._reference = self._prepare(reference8)

    def _prepare(self, frame8: np.ndarray) -> np.ndarray:
        assert self._box is not None
        crop = frame8[self._box].astype(np.float32)
        inside = crop[self._inside]
        return np.where(self._inside, crop - np.float32(inside.mean()), np.float32(0.0))

    def phase_shift(self, frame8: np.ndarray) -> tuple[np.ndarray, float] | str:
        """Translation ``(dx, dy)`` reference -> frame and the peak response, or why not."""
        if self._box is None:
            return "the field of view is too small for a phase correlation"
        (dx, dy), response = cv2.phaseCorrelate(self._reference, self._prepare(frame8), self._hann)
        least = self.config.fallback_global_min_response
        if not np.isfinite(response) or response < least or not np.isfinite([dx, dy]).all():
            return (
                f"phase correlation with the reference found no peak (response "
                f"{response:.3f} < fallback_global_min_response={least:g})"
            )
        return np.array([dx, dy]), float(response)

    def fill(
        self,
        corners_n: np.ndarray,
        flow_n: np.ndarray,
        tracked: np.ndarray,
        corners_v: np.ndarray,
        flow_v: np.ndarray,
        valid: np.ndarray,
        frame8: np.ndarray | None,
    ) -> tuple[np.ndarray, np.ndarray, str] | str:
        """The vascular corners without a prediction moved by one global motion.

        A RANSAC similarity (``cv2.estimateAffinePartial2D``, ``fallback_ransac_px``) of 3
        or more tracked non-vascular corners; else the phase-correlation translation of
        ``frame8`` (when given); else the median flow of the one or two corners tracked.

        Returns
        -------
        (flow_v, valid, note) or str
            As :meth:`Compensator._fill_from_affine`.
        """
        ok = tracked & np.isfinite(flow_n).all(axis=1)
        n_ok = int(ok.sum())
        pts = corners_v.astype(np.float64)
        fill = ~valid
        moved = None
        if n_ok >= 3:
            src = corners_n[ok].astype(np.float32)
            dst = (src + flow_n[ok]).astype(np.float32)
            sim, inliers = _ransac(
                cv2.estimateAffinePartial2D, src, dst, self.config.fallback_ransac_px
            )
            n_in = 0 if inliers is None else int(np.count_nonzero(inliers))
            if sim is not None and n_in >= 3 and np.isfinite(sim).all():
                moved = pts @ sim[:, :2].T + sim[:, 2]
                how = f"a similarity fit of {n_in} of {n_ok} tracked non-vascular corners"
        why = f"{n_ok} tracked non-vascular corners"
        if moved is None and frame8 is not None:
            found = self.phase_shift(frame8)
            if isinstance(found, str):
                why = f"{why}; {found}"
            else:
                shift, response = found
                moved = pts + shift
                how = (
                    f"the phase correlation of the frame with the reference "
                    f"({shift[0]:+.1f}, {shift[1]:+.1f}) px, response {response:.2f}"
                )
        if moved is None and n_ok >= 1:
            shift = np.median(flow_n[ok].astype(np.float64), axis=0)
            moved = pts + shift
            how = f"the median flow of {n_ok} tracked non-vascular corners"
        if moved is None:
            return why
        flow_v = np.where(fill[:, None], moved - pts, flow_v)
        note = f"{int(fill.sum())} vascular corners moved by {how}"
        return flow_v, np.ones_like(valid), note


def _ransac(estimate, src: np.ndarray, dst: np.ndarray, px: float):
    """``estimate`` (cv2.estimateAffine2D or its partial form) by RANSAC at ``px`` pixels:
    (2x3 matrix or None, inlier mask or None)."""
    return estimate(
        src,
        dst,
        method=cv2.RANSAC,
        ransacReprojThreshold=float(px),
        maxIters=2000,
        confidence=0.995,
        refineIters=10,
    )


def _track_split(
    tracker: ReferenceTracker, frames8: np.ndarray, reference: int, corners: CornerSet
) -> tuple[np.ndarray, np.ndarray]:
    """The training tracks (k, N_v + N_n, 2) with the vascular corners tracked on
    :func:`~mrc.engine.window.local_contrast` copies of the contrasted frames (``tracker``,
    on the reference, tracks the non-vascular ones)."""
    config = tracker.config
    contrast8 = local_contrast_frames(frames8, float(config.vascular_track_contrast_px))
    fv, tv = track_contrasted(
        ReferenceTracker(contrast8[reference], config), contrast8, reference, corners.vascular
    )
    fn, tn = track_contrasted(tracker, frames8, reference, corners.nonvascular)
    return np.concatenate([fv, fn], axis=1), np.concatenate([tv, tn], axis=1)


def _learn_model(
    flows: np.ndarray, tracked: np.ndarray, corners: CornerSet, config: MRCConfig
) -> tuple[MotionModel, str]:
    """Algorithm 1 on the training tracks, or the fallback's empty model.

    Returns the model and, when the paper's model could not be learnt (fallback on), the
    error the paper's method stops with; ``""`` otherwise.
    """
    nv = len(corners.vascular)
    try:
        model = fit_motion_model(
            flows[:, :nv],
            flows[:, nv:],
            rho_th=config.rho_th,
            vascular_tracked=tracked[:, :nv],
            nonvascular_tracked=tracked[:, nv:],
            locality_sigma_px=config.locality_sigma_px,
            vascular_points=corners.vascular,
            nonvascular_points=corners.nonvascular,
            fallback_rho_floor=config.fallback_rho_floor if config.fallback else None,
            fallback_max_pairs=config.fallback_max_pairs,
            through_origin=config.model_through_origin,
            pair_model_2d=config.pair_model_2d,
            pair_model_ridge=config.pair_model_ridge,
            pair_model_prior=config.pair_model_prior,
        )
    except ModelError as exc:
        if not config.fallback:
            raise
        floor = config.fallback_rho_floor
        note = f"no pair has rho > rho_th={config.rho_th:g}" + (
            "" if floor is None else f" nor > fallback_rho_floor={floor:g}"
        )
        return MotionModel.empty(nv, len(corners.nonvascular), config.rho_th, note=note), str(exc)
    return model, ""


def _warn_about_model(model: MotionModel, paper_error: str, config: MRCConfig) -> None:
    """Log a fallback model, or the vascular corners the paper's model cannot predict."""
    if model.fallback:
        log.warning(
            "fallback %r (not the paper's model, every roadmap is low-confidence): %s%s",
            model.fallback,
            model.note,
            f" (the paper's method stops here: {paper_error})" if paper_error else "",
        )
        return
    n_unmodelled = model.unmodelled.size
    if n_unmodelled:
        log.warning(
            "%d of %d vascular corners have no non-vascular corner with rho > %.2f and "
            "will not be predicted%s",
            n_unmodelled,
            model.n_vascular,
            config.rho_th,
            " (except through the fallback, on frames the paper's model cannot predict)"
            if config.fallback
            else "",
        )

"""MRC end to end: learn on the contrasted frames, predict the roadmap of live frames.

:class:`Compensator` is the method; what it returns is :mod:`mrc.engine.prediction`'s, its
fallback tiers are :mod:`mrc.engine.fallback`'s and its live tracking
(:class:`~mrc.engine.tracking.LiveCornerTracking`) is shared with GPR and the dense ablation.

Convention: points are ``(x, y)`` pixels, origin top-left; flows go reference -> frame.
"""

from __future__ import annotations

import logging
import time

import numpy as np

from mrc.config import MRCConfig
from mrc.engine._blas import single_threaded_blas
from mrc.engine.checks import (
    FitInputs,
    check_fit_inputs,
    check_nonvascular_flow,
    check_stack,
    check_vessel_mask,
)
from mrc.engine.corners import CornerSet, detect_corners
from mrc.engine.fallback import FallbackTiers, GlobalRegistration, Outcome
from mrc.engine.fb_threshold import probe_fb_threshold
from mrc.engine.model import MotionModel, fit_motion_model
from mrc.engine.predict import (
    VascularFlowPrediction,
    predict_vascular_flow,
    too_far_beyond,
    too_few_predicted,
    too_few_tracked,
)
from mrc.engine.prediction import Prediction, StageTimings, TrainingResult
from mrc.engine.subspace import (
    MotionSubspace,
    TrainingRange,
    VascularNeighbours,
    clean_vascular_training,
)
from mrc.engine.tracking import (
    LiveCornerTracking,
    PointTracker,
    ReferenceTracker,
    TrackResult,
    track_contrasted,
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


class Compensator(LiveCornerTracking, FallbackTiers):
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
            GlobalRegistration(reference_frame, fov_mask, config)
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
        (:func:`~mrc.engine.fb_threshold.fb_threshold_of_run`).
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
        probe = probe_fb_threshold(
            inputs.reference8, inputs.frames8, inputs.reference, corners.nonvascular, config
        )
        fb_threshold, fb_noise = probe.threshold, probe.noise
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
            # The probe's tracks of the reference's neighbours are the non-vascular tracks'
            # first pass there (bit for bit), so those frames are not tracked twice.
            flows, tracked = _track_split(
                tracker,
                inputs.frames8,
                inputs.reference,
                corners,
                probe.first_pass(tracker.config.fb_max_error),
            )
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
    ) -> Outcome:
        """The loss policy: the paper's prediction, degraded or lost, and why.

        A fallback model (learning found no paper pair) makes every frame low-confidence;
        otherwise only the frames the paper's model cannot predict go through the tiers
        (with ``fallback_global``, also those with too few tracked non-vascular corners).
        """
        model, cfg = self.model, self.config
        out = Outcome(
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
        out: Outcome,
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
        self, paper: VascularFlowPrediction, out: Outcome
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


def _track_split(
    tracker: ReferenceTracker,
    frames8: np.ndarray,
    reference: int,
    corners: CornerSet,
    nonvascular_first_pass: dict[int, TrackResult] | None = None,
) -> tuple[np.ndarray, np.ndarray]:
    """The training tracks (k, N_v + N_n, 2) with the vascular corners tracked on
    :func:`~mrc.engine.window.local_contrast` copies of the contrasted frames (``tracker``,
    on the reference, tracks the non-vascular ones, with ``nonvascular_first_pass`` as
    :func:`~mrc.engine.tracking.track_contrasted`'s ``first_pass``)."""
    config = tracker.config
    contrast8 = local_contrast_frames(frames8, float(config.vascular_track_contrast_px))
    fv, tv = track_contrasted(
        ReferenceTracker(contrast8[reference], config), contrast8, reference, corners.vascular
    )
    fn, tn = track_contrasted(
        tracker, frames8, reference, corners.nonvascular, first_pass=nonvascular_first_pass
    )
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

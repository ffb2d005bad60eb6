"""MRC end to end: learn on the contrasted frames, predict the roadmap of live frames.

Convention: points are ``(x, y)`` pixels, origin top-left; flows go reference -> frame.
"""

from __future__ import annotations

import logging
import time
from dataclasses import dataclass, field

import cv2
import numpy as np

from mrc.config import MRCConfig
from mrc.engine.corners import detect_corners
from mrc.engine.model import MotionModel, fit_motion_model
from mrc.engine.outliers import gof_inliers
from mrc.engine.predict import active_pairs, combine_pair_predictions
from mrc.engine.tracking import ReferenceTracker, TrackResult
from mrc.engine.warp import MaskMapper
from mrc.errors import InputError, ModelError

__all__ = [
    "Compensator",
    "FitInputs",
    "IntensityWindow",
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
    fallback : {"", "floor", "affine"}
        The deepest fallback tier used: ``""`` the paper's method, ``"floor"`` pairs
        above ``fallback_rho_floor`` (tier 1), ``"affine"`` a RANSAC affine fit of the
        non-vascular flows (tier 2). See :class:`~mrc.config.MRCConfig`.
    confidence_reason : str
        Why the frame is low-confidence (which tier and why); "" otherwise.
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


@dataclass(frozen=True)
class IntensityWindow:
    """One linear map of a sequence's grey levels to the 8 bits Lucas-Kanade needs.

    The same window is applied to every frame, so brightness is never renormalised per
    frame. For uint8 input it is the identity.
    """

    low: float
    high: float
    identity: bool = False

    @classmethod
    def from_frames(cls, frames: np.ndarray) -> IntensityWindow:
        """Window spanning the full range of ``frames`` (identity for uint8)."""
        if frames.dtype == np.uint8:
            return cls(0.0, 255.0, identity=True)
        lo, hi = float(np.min(frames)), float(np.max(frames))
        return cls(lo, hi if hi > lo else lo + 1.0)

    def apply(self, frame: np.ndarray) -> np.ndarray:
        """Map one frame or a stack to uint8 with this window."""
        if self.identity and frame.dtype == np.uint8:
            return frame
        scaled = (frame.astype(np.float32) - self.low) * (255.0 / (self.high - self.low))
        return np.clip(scaled + 0.5, 0, 255).astype(np.uint8)


def check_stack(frames: np.ndarray, name: str = "contrast_frames") -> None:
    """Validate an image stack ``(k, H, W)`` of real grey levels, or raise InputError."""
    if not isinstance(frames, np.ndarray):
        raise InputError(f"{name}: expected a numpy array (k, H, W), got {type(frames).__name__}")
    if frames.ndim != 3:
        raise InputError(
            f"{name}: expected a stack of shape (k, H, W), got {frames.ndim}-D shape {frames.shape}"
        )
    if frames.dtype == bool or not (
        np.issubdtype(frames.dtype, np.integer) or np.issubdtype(frames.dtype, np.floating)
    ):
        raise InputError(f"{name}: expected integer or float grey levels, got dtype {frames.dtype}")
    if min(frames.shape[1:]) < 32:
        raise InputError(
            f"{name}: frames of {frames.shape[1:]} pixels are too small (need >= 32x32)"
        )
    if np.issubdtype(frames.dtype, np.floating) and not np.isfinite(frames).all():
        raise InputError(f"{name}: contains NaN or infinite values")


def check_vessel_mask(mask: np.ndarray, shape: tuple[int, ...], name: str = "mask") -> np.ndarray:
    """Validate a vessel mask of the frame size and return it as bool, or raise InputError."""
    mask = np.asarray(mask)
    if mask.shape != tuple(shape):
        raise InputError(
            f"{name}: expected shape {tuple(shape)} (the frame size), got {mask.shape}"
        )
    if mask.dtype != bool:
        values = np.unique(mask)
        if not np.isin(values, (0, 1, 255)).all():
            raise InputError(
                f"{name}: expected a binary mask (bool, 0/1 or 0/255), found values {values[:6]}"
            )
        mask = mask > 0
    if not mask.any():
        raise InputError(f"{name}: the vessel mask is empty; draw or segment the vessels first")
    return mask


def _warm_track(
    tracker: ReferenceTracker,
    frame8: np.ndarray,
    points: np.ndarray,
    previous: TrackResult,
    max_level: int,
) -> TrackResult:
    """Track from the neighbouring frame's positions; failures are tracked from scratch."""
    res = tracker.track(frame8, points, initial=previous.points, max_level=max_level)
    retry = ~res.tracked
    if not retry.any():
        return res
    cold = tracker.track(frame8, points[retry])
    pts, flow, ok = res.points.copy(), res.flow.copy(), res.tracked.copy()
    pts[retry], flow[retry], ok[retry] = cold.points, cold.flow, cold.tracked
    fb = None
    if res.fb_error is not None and cold.fb_error is not None:
        fb = res.fb_error.copy()
        fb[retry] = cold.fb_error
    return TrackResult(points=pts, flow=flow, tracked=ok, fb_error=fb)


@dataclass(frozen=True)
class FitInputs:
    """Validated inputs of a method's ``fit``: 8-bit frames and bool masks."""

    config: MRCConfig
    frames8: np.ndarray
    reference: int
    reference8: np.ndarray
    mask: np.ndarray
    fov_mask: np.ndarray | None
    window: IntensityWindow


def check_fit_inputs(
    contrast_frames: np.ndarray,
    reference: int,
    mask: np.ndarray,
    config: MRCConfig | None,
    fov_mask: np.ndarray | None,
    window: IntensityWindow | None,
) -> FitInputs:
    """Validate the inputs of a method's ``fit`` (MRC and every baseline)."""
    config = config or MRCConfig.paper()
    if not isinstance(config, MRCConfig):
        raise InputError(f"config: expected an MRCConfig, got {type(config).__name__}")
    check_stack(contrast_frames)
    k = contrast_frames.shape[0]
    if isinstance(reference, bool) or not isinstance(reference, (int, np.integer)):
        raise InputError(f"reference: expected an int frame index, got {reference!r}")
    if not 0 <= reference < k:
        raise InputError(
            f"reference: index {reference} is out of range for {k} contrasted frames "
            f"(expected 0..{k - 1})"
        )
    if k < 3:
        raise InputError(f"contrast_frames: need at least 3 contrasted frames, got {k}")
    shape = contrast_frames.shape[1:]
    vessel = check_vessel_mask(mask, shape)
    fov = None if fov_mask is None else check_vessel_mask(fov_mask, shape, "fov_mask")
    window = window or IntensityWindow.from_frames(contrast_frames)
    frames8 = np.ascontiguousarray(window.apply(contrast_frames))
    return FitInputs(
        config=config,
        frames8=frames8,
        reference=int(reference),
        reference8=np.ascontiguousarray(frames8[reference]),
        mask=vessel,
        fov_mask=fov,
        window=window,
    )


@dataclass
class _Degraded:
    """What :meth:`Compensator._degrade` made of a frame the paper's model cannot predict."""

    flow_v: np.ndarray
    valid: np.ndarray
    tier: str = ""
    why: list[str] = field(default_factory=list)
    n_inlier: int | None = None
    rejected: tuple[np.ndarray, np.ndarray] | None = None
    failed: bool = False


class Compensator:
    """The MRC method: a model learnt on contrasted frames that maps the roadmap.

    Use :meth:`fit`; the constructor is internal.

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
        tracker: ReferenceTracker,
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
        self._floor_covered = (
            self._modelled
            if self._floor is None
            else self._modelled | (self._floor.pairs_per_vascular > 0)
        )
        self._mapper = MaskMapper(
            reference_mask, sigma_px=config.warp_sigma_px, step=config.warp_grid_step
        )

    @property
    def learning_time_s(self) -> float:
        """Tracking of the contrasted frames plus model fitting, seconds."""
        return self.training.track_s + self.training.fit_s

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
        config, reference, vessel, fov = (
            inputs.config,
            inputs.reference,
            inputs.mask,
            inputs.fov_mask,
        )
        window, frames8, ref8 = inputs.window, inputs.frames8, inputs.reference8
        k = frames8.shape[0]

        t0 = time.perf_counter()
        corners = detect_corners(ref8, vessel, config, fov_mask=fov)
        tracker = ReferenceTracker(ref8, config)
        nv, nn = len(corners.vascular), len(corners.nonvascular)
        all_pts = np.concatenate([corners.vascular, corners.nonvascular])
        flows = np.zeros((k, nv + nn, 2), np.float32)
        tracked = np.ones((k, nv + nn), bool)
        # Outwards from the reference, so a warm start can use the neighbour's tracks; the
        # reference's own flow is zero by definition.
        for order in (range(reference + 1, k), range(reference - 1, -1, -1)):
            previous = None
            for m in order:
                frame8 = np.ascontiguousarray(frames8[m])
                if config.lk_warm_start and previous is not None:
                    res = _warm_track(tracker, frame8, all_pts, previous, config.lk_warm_max_level)
                else:
                    res = tracker.track(frame8, all_pts)
                flows[m] = res.flow
                tracked[m] = res.tracked
                previous = res
        t1 = time.perf_counter()
        paper_error = ""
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
            )
        except ModelError as exc:
            if not config.fallback:
                raise
            paper_error = str(exc)
            floor = config.fallback_rho_floor
            model = MotionModel.empty(
                nv,
                nn,
                config.rho_th,
                note=f"no pair has rho > rho_th={config.rho_th:g}"
                + ("" if floor is None else f" nor > fallback_rho_floor={floor:g}"),
            )
        t2 = time.perf_counter()
        if model.fallback:
            log.warning(
                "fallback %r (not the paper's model, every roadmap is low-confidence): %s%s",
                model.fallback,
                model.note,
                f" (the paper's method stops here: {paper_error})" if paper_error else "",
            )
        n_unmodelled = model.unmodelled.size
        if n_unmodelled and not model.fallback:
            log.warning(
                "%d of %d vascular corners have no non-vascular corner with rho > %.2f and "
                "will not be predicted%s",
                n_unmodelled,
                nv,
                config.rho_th,
                " (except through the fallback, on frames the paper's model cannot predict)"
                if config.fallback
                else "",
            )
        training = TrainingResult(
            vascular_flows=flows[:, :nv],
            nonvascular_flows=flows[:, nv:],
            vascular_tracked=tracked[:, :nv],
            nonvascular_tracked=tracked[:, nv:],
            pairs_per_vascular=model.pairs_per_vascular,
            track_s=t1 - t0,
            fit_s=t2 - t1,
        )
        return cls(
            config=config,
            reference_frame=ref8,
            reference_mask=vessel,
            window=window,
            vascular_corners=corners.vascular,
            nonvascular_corners=corners.nonvascular,
            model=model,
            training=training,
            tracker=tracker,
            fov_mask=fov,
        )

    def predict(self, frame: np.ndarray) -> Prediction:
        """Predict the roadmap of a live frame (Algorithm 2).

        Parameters
        ----------
        frame : ndarray, shape (H, W)
            A live frame R_q with the dtype family of the contrasted frames.

        Returns
        -------
        Prediction
        """
        t0 = time.perf_counter()
        frame = np.asarray(frame)
        if frame.shape != self.reference_frame.shape:
            raise InputError(
                f"frame: expected shape {self.reference_frame.shape} (the reference size), "
                f"got {frame.shape}"
            )
        frame8 = np.ascontiguousarray(self.window.apply(frame))
        res = self._tracker.track(frame8, self.nonvascular_corners)
        t1 = time.perf_counter()
        return self.predict_from_flow(res.flow, res.tracked, track_ms=(t1 - t0) * 1e3, t_start=t0)

    def predict_from_flow(
        self,
        nonvascular_flow: np.ndarray,
        nonvascular_tracked: np.ndarray | None = None,
        *,
        track_ms: float = 0.0,
        t_start: float | None = None,
    ) -> Prediction:
        """Predict the roadmap from given non-vascular flows (no image tracking).

        Parameters
        ----------
        nonvascular_flow : ndarray, shape (N_n, 2)
            Flows of the non-vascular corners, reference -> live frame.
        nonvascular_tracked : ndarray, shape (N_n,), bool, optional
            Tracking status (all tracked when omitted).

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
        corners is still ``lost``.
        """
        includes_tracking = t_start is not None
        t_start = time.perf_counter() if t_start is None else t_start
        cfg = self.config
        model = self.model
        flow_n = np.asarray(nonvascular_flow, np.float64)
        nn = len(self.nonvascular_corners)
        if flow_n.shape != (nn, 2):
            raise InputError(f"nonvascular_flow: expected shape ({nn}, 2), got {flow_n.shape}")
        tracked = (
            np.ones(nn, bool)
            if nonvascular_tracked is None
            else np.asarray(nonvascular_tracked, bool)
        )
        tp = time.perf_counter()
        flow_t = np.ascontiguousarray(flow_n.T)
        pairs_t = model.predict_pairs_t(flow_t)
        active = active_pairs(model, tracked, flow_t)
        tg = time.perf_counter()
        inlier = gof_inliers(pairs_t, model.groups, active, cfg.gof_sigma) if cfg.gof else active
        tw = time.perf_counter()
        flow_v, valid = combine_pair_predictions(model, pairs_t, inlier)
        rejected = active & ~inlier

        modelled = self._modelled
        tracked_frac = float(tracked.mean()) if nn else 0.0
        valid_frac = float(valid[modelled].mean()) if modelled.any() else 0.0
        lost_reason = ""
        # Fallback tier and why: a fallback model (learning found no paper pair) makes every
        # frame low-confidence; otherwise only frames the paper's model cannot predict.
        tier = model.fallback
        why = [model.note] if model.fallback else []
        extra_rejected = extra_inlier = None
        if tracked_frac < cfg.min_tracked_nonvascular_fraction:
            lost_reason = (
                f"only {tracked_frac:.0%} of the non-vascular corners were tracked "
                f"(minimum {cfg.min_tracked_nonvascular_fraction:.0%})"
            )
        elif valid_frac < cfg.min_valid_vascular_fraction:
            reason = (
                f"only {valid_frac:.0%} of the modelled vascular corners could be predicted "
                f"(minimum {cfg.min_valid_vascular_fraction:.0%})"
            )
            if not cfg.fallback:
                lost_reason = reason
            else:
                fb = self._degrade(flow_n, flow_t, tracked, flow_v, valid)
                flow_v, valid, extra_inlier, extra_rejected = (
                    fb.flow_v, fb.valid, fb.n_inlier, fb.rejected
                )
                tier = fb.tier or tier
                if model.fallback != "affine":
                    why.append(reason)
                why.extend(fb.why)
                lost_reason = "; ".join(why) if fb.failed else ""
        lost = bool(lost_reason)
        low_confidence = bool(tier) and not lost
        confidence_reason = f"fallback {tier}: {'; '.join(why)}" if low_confidence else ""
        if low_confidence:
            log.debug("low-confidence roadmap: %s", confidence_reason)
        t_warp = time.perf_counter()
        if lost:
            mask = np.zeros_like(self.reference_mask)
        else:
            mask = self._mapper(self.vascular_corners, flow_v)
        t_end = time.perf_counter()

        n_rej = int(rejected.sum())
        n_in = int(inlier.sum())
        rej_idx = np.flatnonzero(rejected)
        rej_pairs = np.stack(
            [model.pair_vascular[rej_idx], model.pair_nonvascular[rej_idx]], axis=1
        )
        rej_points = self.vascular_corners[model.pair_vascular[rej_idx]] + pairs_t[:, rej_idx].T
        if extra_rejected is not None:  # the floor pairs that predicted a filled corner
            extra_pairs, extra_points = extra_rejected
            n_rej += len(extra_pairs)
            n_in += int(extra_inlier)
            rej_pairs = np.concatenate([rej_pairs, extra_pairs])
            rej_points = np.concatenate([rej_points, extra_points])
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
            timings=StageTimings(
                track_ms=track_ms,
                predict_ms=(tg - tp) * 1e3 + (t_warp - tw) * 1e3,
                gof_ms=(tw - tg) * 1e3,
                warp_ms=(t_end - t_warp) * 1e3,
                total_ms=(t_end - t_start) * 1e3 + (0.0 if includes_tracking else track_ms),
            ),
            lost=lost,
            lost_reason=lost_reason,
            low_confidence=low_confidence,
            fallback=tier if low_confidence else "",
            confidence_reason=confidence_reason,
        )

    def _degrade(
        self,
        flow_n: np.ndarray,
        flow_t: np.ndarray,
        tracked: np.ndarray,
        flow_v: np.ndarray,
        valid: np.ndarray,
    ) -> _Degraded:
        """Fill the vascular corners the paper's model cannot predict, tier by tier.

        Tier 1 (when a floor selection exists) takes the floor pairs; tier 2, when the
        corners covered are still under ``min_valid_vascular_fraction``, the affine fit.
        """
        cfg = self.config
        out = _Degraded(flow_v, valid)
        if self._floor is not None:
            flow_v, valid, out.n_inlier, out.rejected, n_filled = self._fill_from_floor(
                flow_t, tracked, flow_v, valid
            )
            out.flow_v, out.valid, out.tier = flow_v, valid, "floor"
            out.why.append(
                f"{n_filled} vascular corners predicted from pairs with rho > "
                f"fallback_rho_floor={cfg.fallback_rho_floor:g}"
                if n_filled
                else f"no pair with rho > fallback_rho_floor={cfg.fallback_rho_floor:g} "
                "could predict a missing corner"
            )
            covered = self._floor_covered
            frac = float(valid[covered].mean()) if covered.any() else 0.0
            if frac >= cfg.min_valid_vascular_fraction:
                return out
        affine = self._fill_from_affine(flow_n, tracked, flow_v, valid)
        if isinstance(affine, str):
            out.why.append(f"affine fallback failed: {affine}")
            out.failed = True
        else:
            out.flow_v, out.valid, note = affine
            out.tier = "affine"
            out.why.append(note)
        return out

    def _fill_from_floor(
        self,
        flow_t: np.ndarray,
        tracked: np.ndarray,
        flow_v: np.ndarray,
        valid: np.ndarray,
    ) -> tuple[np.ndarray, np.ndarray, int, tuple[np.ndarray, np.ndarray], int]:
        """Tier 1: predict the corners without a paper prediction from the floor pairs.

        The floor pairs go through the same Algorithm 2 (tracked pairs, GOF when on,
        weighted mean); corners the paper's model predicts keep its prediction.

        Returns
        -------
        flow_v : ndarray, shape (N_v, 2), float64
        valid : ndarray, shape (N_v,), bool
        n_inlier : int
            Floor pairs used for the filled corners.
        rejected : tuple of ndarray, shapes (R, 2) int32 and (R, 2) float64
            GOF-rejected floor pairs of the filled corners and where they predicted them.
        n_filled : int
        """
        fm = self._floor
        assert fm is not None
        pairs_f = fm.predict_pairs_t(flow_t)
        active_f = active_pairs(fm, tracked, flow_t)
        cfg = self.config
        inlier_f = gof_inliers(pairs_f, fm.groups, active_f, cfg.gof_sigma) if cfg.gof else active_f
        flow_f, valid_f = combine_pair_predictions(fm, pairs_f, inlier_f)
        fill = valid_f & ~valid
        flow_v = np.where(fill[:, None], flow_f, flow_v)
        of_filled = fill[fm.pair_vascular]
        rej = np.flatnonzero(active_f & ~inlier_f & of_filled)
        rej_pairs = np.stack([fm.pair_vascular[rej], fm.pair_nonvascular[rej]], axis=1)
        rej_points = self.vascular_corners[fm.pair_vascular[rej]] + pairs_f[:, rej].T
        n_inlier = int((inlier_f & of_filled).sum())
        return flow_v, valid | fill, n_inlier, (rej_pairs, rej_points), int(fill.sum())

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
        affine, inliers = cv2.estimateAffine2D(
            src,
            dst,
            method=cv2.RANSAC,
            ransacReprojThreshold=float(self.config.fallback_ransac_px),
            maxIters=2000,
            confidence=0.995,
            refineIters=10,
        )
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

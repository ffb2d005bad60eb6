"""MRC end to end: learn on the contrasted frames, predict the roadmap of live frames.

Convention: points are ``(x, y)`` pixels, origin top-left; flows go reference -> frame.
"""

from __future__ import annotations

import logging
import time
from dataclasses import dataclass

import numpy as np

from mrc.config import MRCConfig
from mrc.corners import detect_corners
from mrc.errors import InputError
from mrc.model import MotionModel, fit_motion_model
from mrc.outliers import gof_inliers
from mrc.predict import active_pairs, combine_pair_predictions
from mrc.tracking import ReferenceTracker, TrackResult
from mrc.warp import MaskMapper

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
        True when tracking is too poor for a confident roadmap.
    lost_reason : str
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
        InputError, NotEnoughCornersError, ModelError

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
        model = fit_motion_model(
            flows[:, :nv],
            flows[:, nv:],
            rho_th=config.rho_th,
            vascular_tracked=tracked[:, :nv],
            nonvascular_tracked=tracked[:, nv:],
            locality_sigma_px=config.locality_sigma_px,
            vascular_points=corners.vascular,
            nonvascular_points=corners.nonvascular,
        )
        t2 = time.perf_counter()
        n_unmodelled = model.unmodelled.size
        if n_unmodelled:
            log.warning(
                "%d of %d vascular corners have no non-vascular corner with rho > %.2f and "
                "will not be predicted",
                n_unmodelled,
                nv,
                config.rho_th,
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
        if tracked_frac < cfg.min_tracked_nonvascular_fraction:
            lost_reason = (
                f"only {tracked_frac:.0%} of the non-vascular corners were tracked "
                f"(minimum {cfg.min_tracked_nonvascular_fraction:.0%})"
            )
        elif valid_frac < cfg.min_valid_vascular_fraction:
            lost_reason = (
                f"only {valid_frac:.0%} of the modelled vascular corners could be predicted "
                f"(minimum {cfg.min_valid_vascular_fraction:.0%})"
            )
        lost = bool(lost_reason)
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
        )

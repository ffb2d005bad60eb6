"""Dense-flow ablation of MRC: DIS optical flow in place of the sparse corners.

The flow from the reference to each frame is computed for every pixel
(``cv2.DISOpticalFlow``, preset MEDIUM). The "corners" are grid pixels: non-vascular ones
every ``nonvascular_step`` pixels outside the dilated vessel mask (and inside the field of
view), vascular ones every ``vascular_step`` pixels inside the mask. The motion-related
model (with ``config.locality_sigma_px`` as MRC), GOF (``config.gof``), prediction and
mask mapping are MRC's own (:func:`mrc.engine.model.fit_motion_model`,
:meth:`mrc.Compensator.predict_from_flow`); the contrasted frames are tracked by
:func:`mrc.engine.tracking.track_contrasted` with :class:`DenseTracker`.

Memory: the model's pair statistics are ``(N_v, N_n, 2)`` float64 arrays (several at once
while fitting), so the grids are subsampled evenly to at most ``max_vascular_points`` x
``max_nonvascular_points`` (default 400 x 1500: 0.6 M pairs, about 10 MB per array).

Convention: points are ``(x, y)`` pixels, origin top-left; flows go reference -> frame.
"""

from __future__ import annotations

import time

import cv2
import numpy as np

from mrc.baselines._common import BaselineMethod, even_subsample
from mrc.config import MRCConfig
from mrc.engine.checks import check_fit_inputs, check_image, check_live_frame, check_shape
from mrc.engine.compensator import Compensator
from mrc.engine.corners import corner_regions
from mrc.engine.model import fit_motion_model
from mrc.engine.prediction import Prediction, TrainingResult
from mrc.engine.tracking import TrackResult, track_contrasted
from mrc.engine.window import IntensityWindow
from mrc.errors import InputError, NotEnoughCornersError

__all__ = ["DenseFlowCompensator", "DenseTracker", "grid_points"]


def grid_points(region: np.ndarray, step: int) -> np.ndarray:
    """Pixels of ``region`` on a grid of ``step`` pixels, (N, 2) float32 ``(x, y)``.

    Convention: ``(x, y)`` pixels, origin top-left.
    """
    sub = np.zeros_like(region, dtype=bool)
    sub[step // 2 :: step, step // 2 :: step] = True
    rows, cols = np.nonzero(region & sub)
    return np.stack([cols, rows], axis=1).astype(np.float32)


class DenseTracker:
    """Reference points moved by DIS dense optical flow (a :class:`PointTracker`).

    Each call computes the flow reference -> frame at every pixel and reads it at the
    points' nearest pixels; a point is tracked where that flow is finite. DIS takes no
    warm start (``warm_max_level`` and ``live_warm_max_level`` are None).

    Parameters
    ----------
    reference : ndarray, shape (H, W), uint8

    Convention
    ----------
    ``(x, y)`` pixels, origin top-left; flows go reference -> frame.
    """

    warm_max_level: int | None = None
    live_warm_max_level: int | None = None
    live_warm_min_tracked: float = 0.0
    warm_retry: bool = True
    warm_from_reference: bool = False

    def __init__(self, reference: np.ndarray) -> None:
        self.reference = check_image(reference, "reference", dtype=np.uint8)
        self._dis = cv2.DISOpticalFlow_create(cv2.DISOPTICAL_FLOW_PRESET_MEDIUM)

    def dense_flow(self, frame8: np.ndarray) -> np.ndarray:
        """DIS flow reference -> ``frame8`` (H, W) uint8, shape (H, W, 2) float32 ``(dx, dy)``."""
        check_image(frame8, "frame", self.reference.shape, dtype=np.uint8)
        return self._dis.calc(self.reference, frame8, None)

    def track(
        self,
        frame: np.ndarray,
        points: np.ndarray,
        *,
        initial: np.ndarray | None = None,
        max_level: int | None = None,
        backward_from_step: bool = False,
    ) -> TrackResult:
        """The dense flow at ``points`` ``(N, 2)``; the warm-start arguments are refused."""
        if initial is not None or max_level is not None or backward_from_step:
            raise InputError("DenseTracker.track: DIS takes no initial guess nor max_level")
        pts = check_shape(points, "points", (None, 2), layout="(N, 2)").astype(np.float32)
        idx = np.rint(pts).astype(np.int64)
        flow = self.dense_flow(frame)[idx[:, 1], idx[:, 0]]
        return TrackResult(points=pts + flow, flow=flow, tracked=np.isfinite(flow).all(axis=1))


class DenseFlowCompensator(BaselineMethod):
    """MRC's model on grid points tracked by dense optical flow (the paper's ablation).

    Use :meth:`fit`. ``config.gof`` switches the Gaussian outlier filter as for MRC.

    Attributes
    ----------
    vascular_corners, nonvascular_corners : ndarray, shape (N_v, 2) / (N_n, 2), float32
        The grid points.
    compensator : Compensator
        MRC's prediction stages on these points.

    References
    ----------
    .. [1] Yang et al., Sec. IV, ablation (Table "ablation": dense with/without GOF).
    .. [2] T. Kroeger, R. Timofte, D. Dai, L. Van Gool, "Fast optical flow using dense
       inverse search", ECCV 2016.

    Examples
    --------
    >>> from mrc.phantom import make_phantom
    >>> ph = make_phantom(seed=0, n_frames=20, n_contrast=14)
    >>> dense = DenseFlowCompensator.fit(ph.frames[:14], ph.reference, ph.reference_mask,
    ...                                  fov_mask=ph.fov_mask)
    >>> dense.dense_flow(ph.frames[18]).shape == (*ph.frames.shape[1:], 2)
    True
    >>> bool(dense.predict(ph.frames[18]).vascular_valid.any())
    True
    """

    method_name = "dense"

    def __init__(
        self, *, compensator: Compensator, tracker: DenseTracker, learning_time_s: float
    ) -> None:
        self.compensator = compensator
        self.reference_mask = compensator.reference_mask
        self.vascular_corners = compensator.vascular_corners
        self.nonvascular_corners = compensator.nonvascular_corners
        self.learning_time_s = learning_time_s
        self._tracker = tracker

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
        nonvascular_step: int = 8,
        vascular_step: int = 8,
        max_vascular_points: int = 400,
        max_nonvascular_points: int = 1500,
    ) -> DenseFlowCompensator:
        """Dense flows of the contrasted frames, then MRC's model on the grid points.

        The parameters below are the ablation's own; the common ones are
        :meth:`mrc.Compensator.fit`'s (``config`` for ``rho_th``, ``locality_sigma_px``,
        ``gof``, the margins, loss and mask mapping).

        Parameters
        ----------
        nonvascular_step, vascular_step : int, keyword-only
            Grid steps, pixels.
        max_vascular_points, max_nonvascular_points : int, keyword-only
            Caps on the grids (even subsampling), which bound the model's memory.

        Returns
        -------
        DenseFlowCompensator

        Raises
        ------
        InputError, NotEnoughCornersError, ModelError
        """
        t0 = time.perf_counter()
        inp = check_fit_inputs(contrast_frames, reference, mask, config, fov_mask, window)
        cfg = inp.config
        vascular, nonvascular = _grid_corners(
            inp.mask,
            corner_regions(inp.mask, cfg, inp.fov_mask)[1] > 0,
            (vascular_step, nonvascular_step),
            (max_vascular_points, max_nonvascular_points),
        )
        n_v, n_n = len(vascular), len(nonvascular)
        if n_v < cfg.min_vascular_corners or n_n < cfg.min_nonvascular_corners:
            raise NotEnoughCornersError(
                f"dense: {n_v} vascular and {n_n} non-vascular grid points (need "
                f"{cfg.min_vascular_corners} and {cfg.min_nonvascular_corners}); "
                "use smaller grid steps"
            )
        tracker = DenseTracker(inp.reference8)
        flows, tracked = track_contrasted(
            tracker, inp.frames8, inp.reference, np.concatenate([vascular, nonvascular])
        )
        t1 = time.perf_counter()
        model = fit_motion_model(
            flows[:, :n_v],
            flows[:, n_v:],
            rho_th=cfg.rho_th,
            vascular_tracked=tracked[:, :n_v],
            nonvascular_tracked=tracked[:, n_v:],
            locality_sigma_px=cfg.locality_sigma_px,
            vascular_points=vascular,
            nonvascular_points=nonvascular,
        )
        t2 = time.perf_counter()
        comp = Compensator(
            config=cfg,
            reference_frame=inp.reference8,
            reference_mask=inp.mask,
            window=inp.window,
            vascular_corners=vascular,
            nonvascular_corners=nonvascular,
            model=model,
            training=TrainingResult.from_tracks(
                flows, tracked, n_v, model, track_s=t1 - t0, fit_s=t2 - t1
            ),
            tracker=tracker,
            fov_mask=inp.fov_mask,
        )
        return cls(compensator=comp, tracker=tracker, learning_time_s=time.perf_counter() - t0)

    def dense_flow(self, frame: np.ndarray) -> np.ndarray:
        """DIS flow reference -> ``frame``, shape (H, W, 2) float32 ``(dx, dy)``."""
        frame8 = check_live_frame(frame, self.reference_mask.shape, self.compensator.window)
        return self._tracker.dense_flow(frame8)

    def predict(self, frame: np.ndarray) -> Prediction:
        """Roadmap of a live frame (MRC's Algorithm 2 on dense-flow grid points)."""
        return self.compensator.predict(frame)


def _grid_corners(
    vascular_region: np.ndarray,
    nonvascular_region: np.ndarray,
    steps: tuple[int, int],
    caps: tuple[int, int],
) -> tuple[np.ndarray, np.ndarray]:
    """Vascular and non-vascular grid points, evenly subsampled to the caps.

    A vessel too thin for the vascular grid gets every vessel pixel (before the cap).
    """
    vascular = even_subsample(grid_points(vascular_region, steps[0]), caps[0])
    if len(vascular) == 0:
        vascular = even_subsample(grid_points(vascular_region, 1), caps[0])
    return vascular, even_subsample(grid_points(nonvascular_region, steps[1]), caps[1])

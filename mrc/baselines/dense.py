"""Dense-flow ablation of MRC: DIS optical flow in place of the sparse corners.

The flow from the reference to each frame is computed for every pixel
(``cv2.DISOpticalFlow``, preset MEDIUM). The "corners" are grid pixels: non-vascular ones
every ``nonvascular_step`` pixels outside the dilated vessel mask (and inside the field of
view), vascular ones every ``vascular_step`` pixels inside the mask. The motion-related
model, GOF (``config.gof``), prediction and mask mapping are MRC's own
(:func:`mrc.engine.model.fit_motion_model`, :class:`mrc.Compensator.predict_from_flow`).

Memory: the model's pair statistics are ``(N_v, N_n, 2)`` float64 arrays (several at once
while fitting), so the grids are subsampled evenly to at most ``max_vascular_points`` x
``max_nonvascular_points`` (default 400 x 1500: 0.6 M pairs, about 10 MB per array).

Convention: points are ``(x, y)`` pixels, origin top-left; flows go reference -> frame.
"""

from __future__ import annotations

import time

import cv2
import numpy as np

from mrc._morphology import disk as _disk
from mrc.baselines._common import BaselineMethod, check_fit_inputs, check_live_frame, even_subsample
from mrc.config import MRCConfig
from mrc.engine.compensator import Compensator, IntensityWindow, Prediction, TrainingResult
from mrc.engine.model import fit_motion_model
from mrc.engine.tracking import ReferenceTracker
from mrc.errors import NotEnoughCornersError

__all__ = ["DenseFlowCompensator", "grid_points"]


def grid_points(region: np.ndarray, step: int) -> np.ndarray:
    """Pixels of ``region`` on a grid of ``step`` pixels, (N, 2) float32 ``(x, y)``.

    Convention: ``(x, y)`` pixels, origin top-left.
    """
    sub = np.zeros_like(region, dtype=bool)
    sub[step // 2 :: step, step // 2 :: step] = True
    rows, cols = np.nonzero(region & sub)
    return np.stack([cols, rows], axis=1).astype(np.float32)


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
    >>> m = DenseFlowCompensator.fit(ph.frames[:14], ph.reference, ph.reference_mask,
    ...                              fov_mask=ph.fov_mask)
    >>> m.predict(ph.frames[18]).lost
    False
    """

    method_name = "dense"

    def __init__(self, *, compensator: Compensator, learning_time_s: float) -> None:
        self.compensator = compensator
        self.reference_mask = compensator.reference_mask
        self.vascular_corners = compensator.vascular_corners
        self.nonvascular_corners = compensator.nonvascular_corners
        self.learning_time_s = learning_time_s
        self._ref8 = compensator.reference_frame
        self._idx = np.rint(self.nonvascular_corners).astype(np.int64)
        self._dis = cv2.DISOpticalFlow_create(cv2.DISOPTICAL_FLOW_PRESET_MEDIUM)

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

        Parameters
        ----------
        contrast_frames : ndarray, shape (k, H, W)
        reference : int
        mask : ndarray, shape (H, W), bool
        config : MRCConfig, optional
            ``rho_th``, ``gof``, margins, loss and mask-mapping parameters.
        fov_mask : ndarray, shape (H, W), bool, optional
        window : IntensityWindow, optional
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
        m8 = inp.mask.astype(np.uint8)
        vascular_region = inp.mask
        nonvascular_region = (
            cv2.dilate(m8, _disk(cfg.vessel_dilation_px + cfg.nonvascular_margin_px)) == 0
        )
        if inp.fov_mask is not None:
            nonvascular_region &= (
                cv2.erode(inp.fov_mask.astype(np.uint8), _disk(cfg.fov_margin_px)) > 0
            )
        vascular = even_subsample(grid_points(vascular_region, vascular_step),
                                  max_vascular_points)
        if len(vascular) == 0:
            vascular = even_subsample(grid_points(vascular_region, 1), max_vascular_points)
        nonvascular = even_subsample(grid_points(nonvascular_region, nonvascular_step),
                                     max_nonvascular_points)
        n_v, n_n = len(vascular), len(nonvascular)
        if n_v < cfg.min_vascular_corners or n_n < cfg.min_nonvascular_corners:
            raise NotEnoughCornersError(
                f"dense: {len(vascular)} vascular and {len(nonvascular)} non-vascular grid "
                f"points (need {cfg.min_vascular_corners} and {cfg.min_nonvascular_corners}); "
                "use smaller grid steps"
            )
        dis = cv2.DISOpticalFlow_create(cv2.DISOPTICAL_FLOW_PRESET_MEDIUM)
        pts = np.concatenate([vascular, nonvascular])
        idx = np.rint(pts).astype(np.int64)
        k = inp.frames8.shape[0]
        flows = np.zeros((k, len(pts), 2), np.float32)
        for m in range(k):
            if m != inp.reference:
                field = dis.calc(inp.reference8, inp.frames8[m], None)
                flows[m] = field[idx[:, 1], idx[:, 0]]
        t1 = time.perf_counter()
        nv = len(vascular)
        model = fit_motion_model(flows[:, :nv], flows[:, nv:], rho_th=cfg.rho_th)
        t2 = time.perf_counter()
        training = TrainingResult(
            vascular_flows=flows[:, :nv],
            nonvascular_flows=flows[:, nv:],
            vascular_tracked=np.ones((k, nv), bool),
            nonvascular_tracked=np.ones((k, len(nonvascular)), bool),
            pairs_per_vascular=model.pairs_per_vascular,
            track_s=t1 - t0,
            fit_s=t2 - t1,
        )
        comp = Compensator(
            config=cfg,
            reference_frame=inp.reference8,
            reference_mask=inp.mask,
            window=inp.window,
            vascular_corners=vascular,
            nonvascular_corners=nonvascular,
            model=model,
            training=training,
            tracker=ReferenceTracker(inp.reference8, cfg),
            fov_mask=inp.fov_mask,
        )
        return cls(compensator=comp, learning_time_s=time.perf_counter() - t0)

    def dense_flow(self, frame: np.ndarray) -> np.ndarray:
        """DIS flow reference -> ``frame``, shape (H, W, 2) float32 ``(dx, dy)``."""
        frame8 = check_live_frame(frame, self.reference_mask.shape, self.compensator.window)
        return self._dis.calc(self._ref8, frame8, None)

    def predict(self, frame: np.ndarray) -> Prediction:
        """Roadmap of a live frame (MRC's Algorithm 2 on dense-flow grid points).

        Parameters
        ----------
        frame : ndarray, shape (H, W)

        Returns
        -------
        Prediction
        """
        t0 = time.perf_counter()
        field = self.dense_flow(frame)
        flow_n = field[self._idx[:, 1], self._idx[:, 0]]
        t1 = time.perf_counter()
        return self.compensator.predict_from_flow(
            flow_n, np.isfinite(flow_n).all(axis=1), track_ms=(t1 - t0) * 1e3, t_start=t0
        )

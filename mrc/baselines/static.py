"""The static roadmap: the reference vessel mask left in place (the clinical status quo).

Convention: points are ``(x, y)`` pixels, origin top-left; flows go reference -> frame.
"""

from __future__ import annotations

import time

import numpy as np

from mrc.baselines._common import EMPTY_POINTS, BaselineMethod, make_prediction
from mrc.config import MRCConfig
from mrc.engine.checks import check_fit_inputs, check_live_frame
from mrc.engine.prediction import Prediction
from mrc.engine.window import IntensityWindow

__all__ = ["StaticRoadmap"]


class StaticRoadmap(BaselineMethod):
    """No motion compensation: every live frame gets the reference mask unchanged.

    Use :meth:`fit`. The prediction has no points (``(0, 2)`` arrays) and is never lost.

    References
    ----------
    .. [1] Yang et al., Sec. I and Fig. 1: conventional static roadmapping, whose error
       under breathing motion motivates dynamic roadmaps.

    Examples
    --------
    >>> from mrc.phantom import make_phantom
    >>> ph = make_phantom(seed=0, n_frames=8, n_contrast=4)
    >>> m = StaticRoadmap.fit(ph.frames[:4], ph.reference, ph.reference_mask)
    >>> bool((m.predict(ph.frames[6]).mask == ph.reference_mask).all())
    True
    """

    method_name = "static"

    def __init__(self, reference_mask: np.ndarray, window: IntensityWindow) -> None:
        self.reference_mask = reference_mask
        self.window = window
        self.vascular_corners = EMPTY_POINTS.copy()
        self.learning_time_s = 0.0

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
    ) -> StaticRoadmap:
        """Validate the inputs and keep the reference mask (nothing is learnt).

        The parameters are :meth:`mrc.Compensator.fit`'s; ``config`` is unused and
        ``fov_mask`` only validated. Raises InputError on bad inputs.
        """
        inputs = check_fit_inputs(contrast_frames, reference, mask, config, fov_mask, window)
        return cls(inputs.mask, inputs.window)

    def predict(self, frame: np.ndarray) -> Prediction:
        """The reference mask, whatever the live ``frame`` ``(H, W)`` shows."""
        t0 = time.perf_counter()
        check_live_frame(frame, self.reference_mask.shape, self.window)
        return make_prediction(
            mask=self.reference_mask.copy(),
            vascular_ref=EMPTY_POINTS,
            vascular_flow=EMPTY_POINTS,
            t_start=t0,
            track_ms=0.0,
            predict_ms=0.0,
            warp_ms=0.0,
        )

"""WSSD baseline (Zhu et al. 2010): one affine motion of the soft tissue moves the vessels.

The affine transform between the reference frame and a live frame is estimated by a
weighted sum of squared differences over the non-vascular region: an inverse-compositional
affine Lucas-Kanade (Gauss-Newton) on an image pyramid. Static structures (spine, table
edge, ruler, collimator border) would pull the estimate towards identity, so each pixel is
weighted by how badly a *static* model explains it over the contrasted frames: a pixel with
a strong gradient whose grey level barely changes while the tissue breathes is static and
gets a weight near zero.

Convention: points are ``(x, y)`` pixels, origin top-left; flows go reference -> frame; the
affine ``A`` (2x3) maps a reference point to its position in the frame.
"""

from __future__ import annotations

import time
from dataclasses import dataclass

import cv2
import numpy as np

from mrc._morphology import disk as _disk
from mrc.baselines._common import BaselineMethod, affine_prediction, mask_grid_points
from mrc.config import MRCConfig
from mrc.engine.checks import check_fit_inputs, check_live_frame
from mrc.engine.prediction import Prediction
from mrc.engine.window import IntensityWindow
from mrc.errors import InputError

__all__ = ["AffineFit", "WSSDCompensator", "estimate_affine_wssd", "static_structure_weights"]

_BLUR_SIGMA = 1.0  # pre-smoothing against quantum noise, pixels
_GRAD_FLOOR = 1.0  # grey levels per pixel added to the gradient norm (flat regions)
_ROW = 512  # width of the point maps handed to cv2.remap


def _smooth(img: np.ndarray) -> np.ndarray:
    """Smoothed line integral of attenuation, in grey-level units.

    X-ray layers multiply in intensity and add in its logarithm, so a static layer can be
    subtracted only in the log domain; ``255 * log1p(I) / log(256)`` keeps the 8-bit range.
    """
    log_img = np.log1p(img.astype(np.float32)) * np.float32(255.0 / np.log(256.0))
    return cv2.GaussianBlur(log_img, (0, 0), _BLUR_SIGMA)


def _gradients(img: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Central differences (grey levels per pixel) along x and y."""
    gx = cv2.Sobel(img, cv2.CV_32F, 1, 0, ksize=1, borderType=cv2.BORDER_REPLICATE) * 0.5
    gy = cv2.Sobel(img, cv2.CV_32F, 0, 1, ksize=1, borderType=cv2.BORDER_REPLICATE) * 0.5
    return gx, gy


def static_structure_weights(
    contrast_frames8: np.ndarray,
    reference: int,
    region: np.ndarray,
    *,
    static_scale_px: float = 0.5,
    static_layer: np.ndarray | None = None,
) -> np.ndarray:
    """Per-pixel WSSD weights that suppress static structures.

    Over the contrasted frames a moving textured pixel changes its grey level by about
    ``|grad I| * d`` for a displacement ``d`` along the gradient, a static one only by
    noise. The ratio ``r = std_t(I) / (|grad I_r| + g0)`` is therefore a displacement
    scale in pixels: near 0 where a static model explains the pixel, about the breathing
    amplitude where it moves. The weight is ``r^2 / (r^2 + s^2)``.

    Parameters
    ----------
    contrast_frames8 : ndarray, shape (k, H, W), uint8
        The contrasted frames.
    reference : int
        Index of the reference frame.
    region : ndarray, shape (H, W), bool
        Pixels allowed to take part (outside the dilated vessels, inside the field of view).
    static_scale_px : float
        ``s``: the displacement scale below which a pixel counts as static.
    static_layer : ndarray, shape (H, W), float32, optional
        Static layer (log domain) subtracted from every frame first.

    Returns
    -------
    ndarray, shape (H, W), float32
        Weights in [0, 1); 0 outside ``region``.

    References
    ----------
    .. [1] Y. Zhu, Y. Tsin, H. Sundar, F. Sauer, "Image-based respiratory motion
       compensation for fluoroscopic coronary roadmapping", MICCAI 2010, LNCS 6363,
       pp. 287-294 (special handling of static structures).
    """
    stack = np.stack([_smooth(f) for f in contrast_frames8])
    if static_layer is not None:
        stack -= static_layer
    tstd = stack.std(axis=0, dtype=np.float64)
    gx, gy = _gradients(stack[reference])
    ratio = tstd / (np.hypot(gx, gy).astype(np.float64) + _GRAD_FLOOR)
    w = ratio**2 / (ratio**2 + static_scale_px**2)
    return np.where(region, w, 0.0).astype(np.float32)


@dataclass(frozen=True)
class AffineFit:
    """Result of one WSSD alignment.

    Attributes
    ----------
    affine : ndarray, shape (2, 3), float64
        Reference -> frame.
    iterations : int
        Gauss-Newton iterations over all pyramid levels.
    residual : float
        Weighted RMS grey-level residual at the finest level.
    converged : bool
    """

    affine: np.ndarray
    iterations: int
    residual: float
    converged: bool


class _Level:
    """Precomputed inverse-compositional data of one pyramid level."""

    def __init__(
        self, template: np.ndarray, weight: np.ndarray, min_weight: float, max_points: int
    ) -> None:
        gx, gy = _gradients(template)
        rows, cols = np.nonzero(weight > min_weight)
        if rows.size > max_points:
            keep = np.linspace(0, rows.size - 1, max_points).round().astype(np.int64)
            rows, cols = rows[keep], cols[keep]
        # cv2.remap wants maps under 32767 on a side: pad the points to rows of _ROW.
        pad = (-rows.size) % _ROW
        rows = np.concatenate([rows, np.zeros(pad, rows.dtype)])
        cols = np.concatenate([cols, np.zeros(pad, cols.dtype)])
        self.x = cols.astype(np.float32)
        self.y = rows.astype(np.float32)
        self.t = template[rows, cols].astype(np.float64)
        self.w = weight[rows, cols].astype(np.float64)
        if pad:
            self.w[-pad:] = 0.0
        ix = gx[rows, cols].astype(np.float64)
        iy = gy[rows, cols].astype(np.float64)
        x, y = self.x.astype(np.float64), self.y.astype(np.float64)
        self.sd = np.stack([ix * x, ix * y, ix, iy * x, iy * y, iy], axis=1)  # (N, 6)
        self.sdw = self.sd * self.w[:, None]
        self.h_inv = np.linalg.pinv(self.sd.T @ self.sdw) if int((self.w > 0).sum()) >= 6 else None
        self.shape = template.shape


def estimate_affine_wssd(
    levels: list[_Level],
    frame_pyramid: list[np.ndarray],
    *,
    max_iter: int = 40,
    tol: float = 1e-3,
) -> AffineFit:
    """Inverse-compositional weighted affine Lucas-Kanade from coarse to fine.

    ``levels[0]`` and ``frame_pyramid[0]`` are full resolution; the pixel ``i`` of level
    ``l + 1`` sits at pixel ``2 i`` of level ``l`` (``cv2.pyrDown``).
    """
    m = np.eye(3)
    total = 0
    converged = False
    residual = float("nan")
    for lvl in range(len(levels) - 1, -1, -1):
        data, img = levels[lvl], frame_pyramid[lvl]
        if lvl < len(levels) - 1:
            m[:2, 2] *= 2.0
        if data.h_inv is None:
            continue
        h, w = img.shape
        converged = False
        for _ in range(max_iter):
            total += 1
            mx = (m[0, 0] * data.x + m[0, 1] * data.y + m[0, 2]).astype(np.float32)
            my = (m[1, 0] * data.x + m[1, 1] * data.y + m[1, 2]).astype(np.float32)
            warped = cv2.remap(
                img, mx.reshape(-1, _ROW), my.reshape(-1, _ROW), cv2.INTER_LINEAR,
                borderMode=cv2.BORDER_REPLICATE,
            ).reshape(-1).astype(np.float64)
            inside = (mx >= 0) & (mx <= w - 1) & (my >= 0) & (my <= h - 1)
            err = np.where(inside, warped - data.t, 0.0)
            dp = data.h_inv @ (data.sdw.T @ err)
            m_dp = np.array([[1 + dp[0], dp[1], dp[2]], [dp[3], 1 + dp[4], dp[5]], [0, 0, 1]])
            try:
                m = m @ np.linalg.inv(m_dp)
            except np.linalg.LinAlgError:
                break
            wsum = float(data.w[inside].sum())
            residual = float(np.sqrt((data.w * err * err).sum() / wsum)) if wsum > 0 else np.inf
            scale = max(h, w)
            if np.abs(dp[2]) + np.abs(dp[5]) + scale * np.abs(dp[[0, 1, 3, 4]]).sum() < tol:
                converged = True
                break
    return AffineFit(affine=m[:2].copy(), iterations=total, residual=residual, converged=converged)


def _pyramid(img: np.ndarray, n_levels: int) -> list[np.ndarray]:
    out = [img]
    for _ in range(n_levels - 1):
        out.append(cv2.pyrDown(out[-1]))
    return out


def _n_levels(shape: tuple[int, int], coarsest_px: int = 48) -> int:
    n = 1
    while min(shape) / 2**n >= coarsest_px and n < 6:
        n += 1
    return n


class WSSDCompensator(BaselineMethod):
    """Roadmap moved by the affine motion of the soft tissue (Zhu et al. 2010).

    Use :meth:`fit`. Learning estimates the static layer and the static-structure weights on
    the contrasted frames and precomputes the template pyramid; each live frame costs one pyramidal
    affine alignment. The prediction's vascular points are the vessel-mask pixels on a
    grid of ``config.warp_grid_step`` pixels, moved by the affine; it has no non-vascular
    corners (the whole weighted region is the "tracker").

    Attributes
    ----------
    weights : ndarray, shape (H, W), float32
        Static-structure weights of the WSSD.
    static_layer : ndarray, shape (H, W), float32
        Log-domain static layer subtracted before aligning (zeros when disabled).
    vascular_corners : ndarray, shape (N, 2), float32
        The vessel sample points.

    References
    ----------
    .. [1] Y. Zhu, Y. Tsin, H. Sundar, F. Sauer, "Image-based respiratory motion
       compensation for fluoroscopic coronary roadmapping", MICCAI 2010, LNCS 6363,
       pp. 287-294.
    .. [2] S. Baker, I. Matthews, "Lucas-Kanade 20 years on: a unifying framework", IJCV 56
       (2004) 221-255 (inverse-compositional algorithm).
    .. [3] Yang et al., Sec. II (WSSD as compared method).

    Examples
    --------
    >>> from mrc.phantom import make_phantom
    >>> ph = make_phantom(seed=0, n_frames=20, n_contrast=10)
    >>> wssd = WSSDCompensator.fit(ph.frames[:10], ph.reference, ph.reference_mask,
    ...                            fov_mask=ph.fov_mask)
    >>> affine = wssd.estimate(ph.frames[15]).affine  # (2, 3), reference -> frame
    >>> bool(0.9 < np.linalg.det(affine[:, :2]) < 1.1), wssd.predict(ph.frames[15]).lost
    (True, False)
    """

    method_name = "wssd"

    def __init__(
        self,
        *,
        reference_mask: np.ndarray,
        window: IntensityWindow,
        weights: np.ndarray,
        static_layer: np.ndarray,
        levels: list[_Level],
        learning_time_s: float,
        max_iter: int,
        grid_step: int,
    ) -> None:
        self.reference_mask = reference_mask
        self.window = window
        self.weights = weights
        self.static_layer = static_layer
        self.learning_time_s = learning_time_s
        self.vascular_corners = mask_grid_points(reference_mask, grid_step)
        self._levels = levels
        self._max_iter = max_iter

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
        static_scale_px: float = 0.5,
        subtract_static_layer: bool = False,
        max_iter: int = 40,
        max_points: int = 40_000,
    ) -> WSSDCompensator:
        """Learn the static-structure weights and the template pyramid.

        The parameters below are WSSD's own; the common ones are :meth:`mrc.Compensator.fit`'s.
        The vessel mask, grown by ``config.vessel_dilation_px +
        config.nonvascular_margin_px``, and the border of the field of view (eroded by
        ``config.fov_margin_px``) are excluded from the WSSD; ``config.warp_grid_step`` spaces
        the vessel sample points.

        Parameters
        ----------
        static_scale_px : float, keyword-only
            Displacement scale below which a pixel counts as static
            (:func:`static_structure_weights`).
        subtract_static_layer : bool, keyword-only
            Subtract the static layer, the temporal median of the contrasted frames in the
            log domain, from the template and every live frame before aligning: X-ray
            layers add in the log domain, so a static structure superimposed on moving
            tissue cancels exactly (what remains static is a blurred copy of the tissue).
            Off by default: when most contrasted frames sit near one respiratory phase
            (as on the phantom) the median is the reference frame itself and the
            subtraction erases the moving tissue too (MD 9 mm instead of 0.13 mm on
            ``make_phantom(seed=0)``).
        max_iter : int, keyword-only
            Gauss-Newton iterations per pyramid level.
        max_points : int, keyword-only
            At most this many weighted pixels per pyramid level (evenly subsampled), which
            bounds the per-frame cost at full resolution.

        Returns
        -------
        WSSDCompensator

        Raises
        ------
        InputError
            Bad inputs, or no pixel keeps a weight (nothing moves over the contrasted
            frames).
        """
        t0 = time.perf_counter()
        inp = check_fit_inputs(contrast_frames, reference, mask, config, fov_mask, window)
        if static_scale_px <= 0:
            raise InputError(
                f"static_scale_px: expected > 0, got {static_scale_px!r}",
                param="static_scale_px",
            )
        cfg = inp.config
        grow = cfg.vessel_dilation_px + cfg.nonvascular_margin_px + 2
        region = cv2.dilate(inp.mask.astype(np.uint8), _disk(grow)) == 0
        if inp.fov_mask is not None:
            fov = inp.fov_mask.astype(np.uint8)
            region &= cv2.erode(fov, _disk(cfg.fov_margin_px + 2)) > 0
        static = (
            np.median(np.stack([_smooth(f) for f in inp.frames8]), axis=0).astype(np.float32)
            if subtract_static_layer
            else np.zeros(inp.mask.shape, np.float32)
        )
        weights = static_structure_weights(
            inp.frames8, inp.reference, region, static_scale_px=static_scale_px,
            static_layer=static,
        )
        if float(weights.max()) < 0.05:
            raise InputError(
                "WSSD: every non-vascular pixel looks static over the contrasted frames; "
                "the contrasted frames must show breathing motion"
            )
        n_levels = _n_levels(inp.mask.shape)
        tpl = _pyramid(_smooth(inp.reference8) - static, n_levels)
        wts = _pyramid(weights, n_levels)
        levels = [_Level(t, w, 0.05, max_points) for t, w in zip(tpl, wts, strict=True)]
        return cls(
            reference_mask=inp.mask,
            window=inp.window,
            weights=weights,
            static_layer=static,
            levels=levels,
            learning_time_s=time.perf_counter() - t0,
            max_iter=max_iter,
            grid_step=cfg.warp_grid_step,
        )

    def estimate(self, frame: np.ndarray) -> AffineFit:
        """Affine transform reference -> ``frame`` (H, W) by weighted affine LK."""
        frame8 = check_live_frame(frame, self.reference_mask.shape, self.window)
        pyr = _pyramid(_smooth(frame8) - self.static_layer, len(self._levels))
        return estimate_affine_wssd(self._levels, pyr, max_iter=self._max_iter)

    def predict(self, frame: np.ndarray) -> Prediction:
        """Roadmap of a live frame ``(H, W)``: the reference mask moved by the tissue's affine.

        ``lost`` when the alignment diverges (non-finite, a scale outside [0.7, 1.4] or a
        shift beyond half the image).
        """
        t0 = time.perf_counter()
        fit = self.estimate(frame)
        t1 = time.perf_counter()
        a = fit.affine
        h, w = self.reference_mask.shape
        reason = ""
        det = float(np.linalg.det(a[:, :2])) if np.isfinite(a).all() else float("nan")
        if not np.isfinite(det) or not 0.7 < det < 1.4:
            reason = f"the WSSD alignment diverged (affine determinant {det:.3g})"
        elif np.abs(a[:, 2]).max() > 0.5 * max(h, w):
            reason = f"the WSSD alignment diverged (shift {a[:, 2].round(1).tolist()} px)"
        return affine_prediction(a, self.reference_mask, self.vascular_corners,
                                 lost_reason=reason, t_start=t0, t_tracked=t1)

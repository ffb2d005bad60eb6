"""CRD baseline (Wagner et al. 2021): vessel affine driven by the diaphragm position.

A respiratory state is read from each image as the cranio-caudal (y) shift of the
diaphragm: the strongest bright-above / dark-below horizontal step edge (lung over liver)
in the reference frame is located once, and its intensity profile, averaged over a column
band, is matched by normalised cross-correlation in every frame. Over the contrasted frames
the vessels' affine transform (Lucas-Kanade tracks of the vascular corners,
``cv2.estimateAffine2D``) is regressed linearly on that state; a live frame costs one 1-D
profile match and one affine warp of the mask.

The method needs the diaphragm in the field of view; :meth:`CRDCompensator.fit` refuses
with :class:`~mrc.errors.UnsupportedMethodError` when no strong, wide, consistent and moving
edge is found.

Convention: points are ``(x, y)`` pixels, origin top-left; flows go reference -> frame; the
state is the diaphragm's downward shift from the reference frame, pixels.
"""

from __future__ import annotations

import time
from dataclasses import dataclass

import cv2
import numpy as np

from mrc.baselines._common import BaselineMethod, affine_prediction
from mrc.config import MRCConfig
from mrc.engine.checks import check_fit_inputs, check_live_frame
from mrc.engine.corners import detect_corners
from mrc.engine.prediction import Prediction
from mrc.engine.tracking import ReferenceTracker, track_contrasted
from mrc.engine.window import IntensityWindow
from mrc.errors import InputError, UnsupportedMethodError

__all__ = ["CRDCompensator", "DiaphragmTracker", "find_diaphragm"]

_SMOOTH_SIGMA = 2.0
_EDGE_HALF_PX = 24  # height of the mean windows above and below the edge
_EDGE_GAP_PX = 3


@dataclass(frozen=True)
class DiaphragmEdge:
    """The diaphragm edge found in the reference frame.

    Attributes
    ----------
    y : int
        Row of the edge in the chosen band.
    columns : tuple of int
        ``(c0, c1)``: the column band of the profile.
    contrast : float
        Mean grey level above minus below the edge (8-bit units).
    extent_px : int
        Width of the contiguous run of column bands that show the edge.
    """

    y: int
    columns: tuple[int, int]
    contrast: float
    extent_px: int


def _smooth(img: np.ndarray) -> np.ndarray:
    return cv2.GaussianBlur(img.astype(np.float32), (0, 0), _SMOOTH_SIGMA)


def _step_response(img: np.ndarray, valid: np.ndarray) -> np.ndarray:
    """Mean of the rows above minus below each pixel, NaN where a window leaves ``valid``."""
    h_win, gap = _EDGE_HALF_PX, _EDGE_GAP_PX
    h = img.shape[0]
    c = np.zeros((h + 1, img.shape[1]))
    c[1:] = np.cumsum(img, axis=0, dtype=np.float64)
    cv = np.zeros_like(c)
    cv[1:] = np.cumsum(valid, axis=0, dtype=np.float64)
    out = np.full(img.shape, np.nan)
    ys = np.arange(h_win + gap, h - h_win - gap)
    above = (c[ys - gap] - c[ys - gap - h_win]) / h_win
    below = (c[ys + gap + h_win] - c[ys + gap]) / h_win
    full = ((cv[ys - gap] - cv[ys - gap - h_win]) >= h_win - 0.5) & (
        (cv[ys + gap + h_win] - cv[ys + gap]) >= h_win - 0.5
    )
    out[ys] = np.where(full, above - below, np.nan)
    return out


def find_diaphragm(
    reference8: np.ndarray,
    fov_mask: np.ndarray | None = None,
    *,
    min_contrast: float = 60.0,
    min_extent_fraction: float = 0.15,
) -> tuple[DiaphragmEdge | None, str]:
    """Locate the diaphragm as the strongest wide bright-above/dark-below step edge.

    Parameters
    ----------
    reference8 : ndarray, shape (H, W), uint8
        Reference frame (attenuating structures dark: lung bright above the liver).
    fov_mask : ndarray, shape (H, W), bool, optional
        Field of view; the mean windows must lie inside it.
    min_contrast : float
        Grey-level step (8-bit) the edge must reach.
    min_extent_fraction : float
        Share of the image width over which neighbouring column bands show at least half
        that step.

    Returns
    -------
    edge : DiaphragmEdge or None
        None when no edge passes both tests.
    why : str
        What was found, for the error message.

    Convention
    ----------
    Rows ``y`` grow downwards (caudal); the edge is where brightness falls going down.
    """
    h, w = reference8.shape
    valid = np.ones((h, w), bool) if fov_mask is None else fov_mask
    resp = _step_response(_smooth(reference8), valid)
    band = max(8, w // 32)
    n_bands = w // band
    best_val = np.full(n_bands, -np.inf)
    best_y = np.zeros(n_bands, int)
    for b in range(n_bands):
        prof = resp[:, b * band : (b + 1) * band]
        ok = np.isfinite(prof).all(axis=1)
        if not ok.any():
            continue
        mean = np.where(ok, np.nan_to_num(prof).mean(axis=1), -np.inf)
        best_y[b] = int(np.argmax(mean))
        best_val[b] = float(mean[best_y[b]])
    if not np.isfinite(best_val).any():
        return None, "no column band of the field of view is tall enough to hold an edge"
    b0 = int(np.argmax(best_val))
    contrast = float(best_val[b0])
    lo = hi = b0
    while lo > 0 and best_val[lo - 1] >= 0.5 * contrast:
        lo -= 1
    while hi < n_bands - 1 and best_val[hi + 1] >= 0.5 * contrast:
        hi += 1
    extent = (hi - lo + 1) * band
    why = (
        f"the strongest bright-above/dark-below edge has a step of {contrast:.1f} grey levels "
        f"over {extent} px (need >= {min_contrast:g} over >= {min_extent_fraction:.0%} of "
        f"the {w} px width)"
    )
    if contrast < min_contrast or extent < min_extent_fraction * w:
        return None, why
    c0, c1 = max(b0 - 1, 0) * band, min(b0 + 2, n_bands) * band
    return DiaphragmEdge(y=int(best_y[b0]), columns=(c0, c1), contrast=contrast,
                         extent_px=extent), why


class DiaphragmTracker:
    """Respiratory state of a frame: the diaphragm's y shift by 1-D profile matching.

    Parameters
    ----------
    reference8 : ndarray, shape (H, W), uint8
    edge : DiaphragmEdge
    max_shift_px : int
        Search range of the shift, pixels.
    half_window_px : int
        Half height of the matched profile.

    References
    ----------
    .. [1] M. Wagner et al., "Real-time respiratory motion compensation for roadmapping",
       2021 (respiratory state from the diaphragm position).
    """

    def __init__(
        self,
        reference8: np.ndarray,
        edge: DiaphragmEdge,
        *,
        max_shift_px: int = 64,
        half_window_px: int = 40,
    ) -> None:
        h = reference8.shape[0]
        self.edge = edge
        self.half = min(half_window_px, edge.y, h - 1 - edge.y)
        self.max_shift = max_shift_px
        self._template = self._profile(reference8)[self._rows(0)]
        self._template = self._template - self._template.mean()
        self._tnorm = float(np.linalg.norm(self._template)) or 1.0
        self._h = h

    def _profile(self, frame8: np.ndarray) -> np.ndarray:
        c0, c1 = self.edge.columns
        return _smooth(frame8[:, c0:c1]).mean(axis=1, dtype=np.float64)

    def _rows(self, shift: int) -> slice:
        return slice(self.edge.y - self.half + shift, self.edge.y + self.half + 1 + shift)

    def state(self, frame8: np.ndarray) -> tuple[float, float]:
        """Shift (pixels, positive downwards) and its normalised cross-correlation."""
        prof = self._profile(frame8)
        shifts = [
            s for s in range(-self.max_shift, self.max_shift + 1)
            if self.edge.y - self.half + s >= 0 and self.edge.y + self.half + 1 + s <= self._h
        ]
        ncc = np.empty(len(shifts))
        for i, s in enumerate(shifts):
            seg = prof[self._rows(s)]
            seg = seg - seg.mean()
            ncc[i] = float(seg @ self._template) / (
                (float(np.linalg.norm(seg)) or 1.0) * self._tnorm
            )
        i = int(np.argmax(ncc))
        sub = 0.0
        if 0 < i < len(ncc) - 1:
            den = ncc[i - 1] - 2 * ncc[i] + ncc[i + 1]
            if den < 0:
                sub = 0.5 * (ncc[i - 1] - ncc[i + 1]) / den
        at_bound = i in (0, len(ncc) - 1)
        return float(shifts[i] + sub), float(ncc[i]) if not at_bound else float("nan")


def _vessel_affines(
    tracker: ReferenceTracker, frames8: np.ndarray, reference: int, vascular: np.ndarray
) -> np.ndarray:
    """Affine reference -> frame of the tracked vascular corners in each contrasted frame.

    Returns ``(k, 2, 3)`` float64: the identity at the reference, NaN where fewer than 3
    corners were tracked or RANSAC found no affine.
    """
    flows, tracked = track_contrasted(tracker, frames8, reference, vascular)
    affines = np.full((len(frames8), 2, 3), np.nan)
    affines[reference] = np.eye(2, 3)
    for m, (flow, ok) in enumerate(zip(flows, tracked, strict=True)):
        if m == reference or ok.sum() < 3:
            continue
        a, _ = cv2.estimateAffine2D(
            vascular[ok], (vascular + flow)[ok], method=cv2.RANSAC, ransacReprojThreshold=2.0
        )
        if a is not None:
            affines[m] = a
    return affines


class CRDCompensator(BaselineMethod):
    """Roadmap moved by an affine transform predicted linearly from the diaphragm state.

    Use :meth:`fit`. The prediction's vascular points are the vascular Shi-Tomasi corners
    moved by the predicted affine; it has no non-vascular corners.

    Attributes
    ----------
    tracker : DiaphragmTracker
    states : ndarray, shape (k,), float64
        Respiratory state of each contrasted frame.
    affines : ndarray, shape (k, 2, 3), float64
        Vessel affine of each contrasted frame (NaN where it could not be estimated).
    coef : ndarray, shape (2, 6), float64
        Affine parameters ``A - [I | 0]`` (row-major) = ``coef[0] * state + coef[1]``.
    vascular_corners : ndarray, shape (N_v, 2), float32

    References
    ----------
    .. [1] M. Wagner, S. Schafer, C. Strother, C. Mistretta, "Real-time respiratory motion
       compensation for roadmapping" (CRD), 2021; Yang et al., Sec. II and IV.

    Examples
    --------
    >>> from mrc.phantom import make_phantom
    >>> ph = make_phantom(seed=0, n_frames=20, n_contrast=14)
    >>> crd = CRDCompensator.fit(ph.frames[:14], ph.reference, ph.reference_mask,
    ...                          fov_mask=ph.fov_mask)
    >>> shift, ncc = crd.tracker.state(crd.window.apply(ph.frames[18]))
    >>> bool(ncc > crd.min_ncc), crd.predict(ph.frames[18]).lost
    (True, False)
    """

    method_name = "crd"

    def __init__(
        self,
        *,
        reference_mask: np.ndarray,
        window: IntensityWindow,
        tracker: DiaphragmTracker,
        states: np.ndarray,
        affines: np.ndarray,
        coef: np.ndarray,
        vascular_corners: np.ndarray,
        learning_time_s: float,
        min_ncc: float,
    ) -> None:
        self.reference_mask = reference_mask
        self.window = window
        self.tracker = tracker
        self.states = states
        self.affines = affines
        self.coef = coef
        self.vascular_corners = vascular_corners
        self.learning_time_s = learning_time_s
        self.min_ncc = min_ncc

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
        min_contrast: float = 60.0,
        min_ncc: float = 0.8,
        min_motion_px: float = 1.0,
    ) -> CRDCompensator:
        """Find the diaphragm and fit the state -> vessel affine regression.

        The parameters below are CRD's own; the common ones are :meth:`mrc.Compensator.fit`'s
        (``config`` for the vascular corners and their Lucas-Kanade tracks).

        Parameters
        ----------
        min_contrast : float, keyword-only
            Grey-level step the diaphragm edge must reach (:func:`find_diaphragm`).
        min_ncc : float, keyword-only
            Median profile correlation over the contrasted frames for the edge to count as
            consistent; a live frame below it is reported lost.
        min_motion_px : float, keyword-only
            The state must vary by at least this much over the contrasted frames.

        Returns
        -------
        CRDCompensator

        Raises
        ------
        UnsupportedMethodError
            No diaphragm in the field of view, or it does not move consistently.
        InputError, NotEnoughCornersError
        """
        t0 = time.perf_counter()
        inp = check_fit_inputs(contrast_frames, reference, mask, config, fov_mask, window)
        if not 0.0 < min_ncc < 1.0:
            raise InputError(f"min_ncc: expected 0 < min_ncc < 1, got {min_ncc!r}", param="min_ncc")
        edge, why = find_diaphragm(inp.reference8, inp.fov_mask, min_contrast=min_contrast)
        if edge is None:
            raise UnsupportedMethodError(
                f"CRD needs the diaphragm in the field of view; none found in the reference "
                f"frame: {why}. Use another method (mrc, wssd) for this sequence"
            )
        tracker = DiaphragmTracker(inp.reference8, edge)
        k = inp.frames8.shape[0]
        states = np.zeros(k)
        nccs = np.ones(k)
        for m in range(k):
            if m != inp.reference:
                states[m], nccs[m] = tracker.state(inp.frames8[m])
        median_ncc = float(np.nanmedian(nccs)) if np.isfinite(nccs).any() else 0.0
        if median_ncc < min_ncc:
            raise UnsupportedMethodError(
                f"CRD needs the diaphragm in the field of view; the edge at y={edge.y} is not "
                f"consistent over the contrasted frames (median profile correlation "
                f"{median_ncc:.2f} < {min_ncc:g})"
            )
        if np.ptp(states) < min_motion_px:
            raise UnsupportedMethodError(
                f"CRD needs a moving diaphragm; the edge at y={edge.y} moves by only "
                f"{np.ptp(states):.2f} px over the contrasted frames (need >= {min_motion_px:g})"
            )
        vascular = detect_corners(
            inp.reference8, inp.mask, inp.config, fov_mask=inp.fov_mask
        ).vascular
        affines = _vessel_affines(
            ReferenceTracker(inp.reference8, inp.config), inp.frames8, inp.reference, vascular
        )
        use = np.isfinite(affines).all(axis=(1, 2)) & np.isfinite(nccs)
        if use.sum() < 3:
            raise UnsupportedMethodError(
                f"CRD: the vessel affine could be estimated in only {int(use.sum())} of {k} "
                "contrasted frames (need 3)"
            )
        params = (affines[use] - np.eye(2, 3)).reshape(-1, 6)
        design = np.stack([states[use], np.ones(int(use.sum()))], axis=1)
        coef, *_ = np.linalg.lstsq(design, params, rcond=None)
        return cls(
            reference_mask=inp.mask,
            window=inp.window,
            tracker=tracker,
            states=states,
            affines=affines,
            coef=coef,
            vascular_corners=vascular,
            learning_time_s=time.perf_counter() - t0,
            min_ncc=min_ncc,
        )

    def affine_at(self, state: float) -> np.ndarray:
        """Predicted vessel affine (2, 3) at a respiratory state (pixels)."""
        return np.eye(2, 3) + (self.coef[0] * state + self.coef[1]).reshape(2, 3)

    def predict(self, frame: np.ndarray) -> Prediction:
        """Roadmap of a live frame ``(H, W)`` from its diaphragm state.

        ``lost`` when the diaphragm profile is not found (correlation below ``min_ncc`` or
        the shift at the end of the search range).
        """
        t0 = time.perf_counter()
        frame8 = check_live_frame(frame, self.reference_mask.shape, self.window)
        state, ncc = self.tracker.state(frame8)
        t1 = time.perf_counter()
        reason = ""
        if not np.isfinite(ncc):
            reason = "the diaphragm left the search range of its profile"
        elif ncc < self.min_ncc:
            reason = f"the diaphragm profile matches poorly (correlation {ncc:.2f})"
        return affine_prediction(self.affine_at(state), self.reference_mask,
                                 self.vascular_corners, lost_reason=reason, t_start=t0,
                                 t_tracked=t1)

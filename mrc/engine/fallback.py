"""The fallback tiers (not in the paper): a roadmap where the paper's model gives none.

When the paper's model cannot predict enough of the vascular corners of a live frame
(``config.fallback``), the corners are filled tier by tier and the frame is marked
low-confidence: tier 1 ``floor`` (the pairs above ``fallback_rho_floor``), tier 2 ``affine``
(a RANSAC affine fit of the tracked non-vascular corners), tier 3 ``global``
(``fallback_global``: one similarity, phase-correlation translation or median flow of the
whole roadmap, :class:`GlobalRegistration`). :class:`FallbackTiers` holds the tiers of
:class:`~mrc.engine.compensator.Compensator`; :class:`Outcome` is what they make of a frame.

Convention: points are ``(x, y)`` pixels, origin top-left; flows go reference -> frame.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import cv2
import numpy as np

from mrc.config import MRCConfig
from mrc.engine.model import MotionModel
from mrc.engine.predict import predict_vascular_flow

__all__ = ["FallbackTiers", "GlobalRegistration", "Outcome"]


@dataclass
class Outcome:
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


class FallbackTiers:
    """The fallback tiers of :class:`~mrc.engine.compensator.Compensator` (a mixin).

    The class using it provides ``config``, the reference ``vascular_corners`` and
    ``nonvascular_corners``, ``_floor`` (the floor selection, or None), ``_floor_covered``
    (the vascular corners the paper's or the floor model covers) and ``_global`` (the
    tier-3 :class:`GlobalRegistration`, or None).
    """

    config: MRCConfig
    vascular_corners: np.ndarray
    nonvascular_corners: np.ndarray
    _floor: MotionModel | None
    _floor_covered: np.ndarray
    _global: GlobalRegistration | None

    def _degrade(
        self,
        flow_n: np.ndarray,
        tracked: np.ndarray,
        out: Outcome,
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

    def _fill_from_floor(self, flow_n: np.ndarray, tracked: np.ndarray, out: Outcome) -> int:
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


class GlobalRegistration:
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
            As :meth:`FallbackTiers._fill_from_affine`.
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

"""The one run loop: fit each method on the contrasted frames, then predict every frame.

:func:`mrc.pipeline.run_sequence` (the command line), the Rerun recorder
(:func:`mrc_viewer.recording.record_run`) and the browser app drive this loop and observe
it; none of them writes its own. It validates the run, fits the methods in order, predicts
frame after frame (all methods on one frame before the next), and keeps per method what a
:class:`~mrc.pipeline.RunResult` holds.

Convention: frame indices are positions in the whole sequence.
"""

from __future__ import annotations

from collections.abc import Iterator, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

from mrc.config import MRCConfig
from mrc.engine.compensator import IntensityWindow, Prediction, check_stack
from mrc.engine.model import FALLBACK_TIERS
from mrc.errors import InputError
from mrc.methods import Method, get_method

__all__ = ["RunLoop", "RunResult", "fit_method", "validate_run_spec"]


# Fixed-width unicode: saved into .npz without pickling.
_TIER_DTYPE = f"<U{max(len(t) for t in FALLBACK_TIERS)}"


def validate_run_spec(
    n_frames: int, reference: int, contrast_frames: Sequence[int]
) -> tuple[int, tuple[int, ...]]:
    """Check reference and contrasted frames against the sequence length."""
    cf = tuple(int(i) for i in contrast_frames)
    if len(cf) < 3:
        raise InputError(f"contrast frames: need at least 3 contrasted frames, got {len(cf)}")
    if not all(0 <= i < n_frames for i in cf):
        raise InputError(f"contrast frames {cf} fall outside the sequence of {n_frames} frames")
    if not 0 <= reference < n_frames:
        raise InputError(
            f"reference: frame {reference} is out of range for {n_frames} frames "
            f"(0..{n_frames - 1})"
        )
    if reference not in cf:
        raise InputError(
            f"reference: frame {reference} is not one of the contrasted frames "
            f"{cf[0]}..{cf[-1]}; pick a contrasted frame"
        )
    return int(reference), cf


def fit_method(
    method: str,
    frames: np.ndarray,
    *,
    reference: int,
    contrast_frames: Sequence[int],
    mask: np.ndarray,
    config: MRCConfig | None = None,
    fov_mask: np.ndarray | None = None,
) -> Method:
    """Fit ``method`` on the contrasted frames of a sequence.

    Parameters
    ----------
    method : str
        A key of :data:`METHODS` (``"mrc"`` or a baseline).
    frames : ndarray, shape (T, H, W)
        The whole sequence.
    reference : int
        Reference frame index in the sequence.
    contrast_frames : sequence of int
        Indices of the contrasted frames (they include the reference).
    mask : ndarray, shape (H, W), bool
        Vessel mask of the reference frame.
    config : MRCConfig, optional
    fov_mask : ndarray, shape (H, W), bool, optional

    Returns
    -------
    Method
    """
    cls = get_method(method)
    check_stack(frames, "frames")
    reference, cf = validate_run_spec(frames.shape[0], reference, contrast_frames)
    window = IntensityWindow.from_frames(frames)
    stack = frames[list(cf)]
    return cls.fit(stack, cf.index(reference), mask, config, fov_mask=fov_mask, window=window)


@dataclass(frozen=True)
class RunResult:
    """Everything a run of one method over one sequence produced.

    Attributes
    ----------
    masks : ndarray, shape (T, H, W), bool
        Predicted roadmap of every frame (training frames included).
    lost : ndarray, shape (T,), bool
    ms_per_frame : ndarray, shape (T,), float64
        Wall time of each prediction.
    vascular_flows : ndarray, shape (T, N_v, 2), float32
        Predicted flows (NaN where not predicted); N_v = 0 for dense baselines.
    vascular_corners : ndarray, shape (N_v, 2), float32
        Reference positions of the vascular corners.
    reference, contrast_frames : int, tuple of int
    learning_time_s : float
    method : str
    config : dict
    low_confidence : ndarray, shape (T,), bool
        Frames whose roadmap came through a fallback tier (``Prediction.low_confidence``);
        all False when omitted (older run files, methods without a fallback).
    fallback : ndarray, shape (T,), str
        Fallback tier of each frame, one of :data:`mrc.engine.model.FALLBACK_TIERS`: ``""`` the
        paper's method (or a lost frame), ``"floor"`` tier 1, ``"affine"`` tier 2; all
        ``""`` when omitted.
    model_fallback : str
        ``""`` when the method learnt the paper's model; ``"floor"`` or ``"affine"`` when
        learning fell back (then every frame is low-confidence).
    model_note : str
        Why the model fell back ("" otherwise).
    """

    masks: np.ndarray
    lost: np.ndarray
    ms_per_frame: np.ndarray
    vascular_flows: np.ndarray
    vascular_corners: np.ndarray
    reference: int
    contrast_frames: tuple[int, ...]
    learning_time_s: float
    method: str
    config: dict[str, Any]
    low_confidence: np.ndarray | None = None
    fallback: np.ndarray | None = None
    model_fallback: str = ""
    model_note: str = ""

    def __post_init__(self) -> None:
        t = len(self.lost)
        low = np.zeros(t, bool) if self.low_confidence is None else self.low_confidence
        tiers = np.full(t, "", _TIER_DTYPE) if self.fallback is None else self.fallback
        low, tiers = np.asarray(low, bool), np.asarray(tiers, _TIER_DTYPE)
        if low.shape != (t,) or tiers.shape != (t,):
            raise InputError(
                f"RunResult: low_confidence and fallback must have shape ({t},), got "
                f"{low.shape} and {tiers.shape}"
            )
        if not np.isin(tiers, FALLBACK_TIERS).all():
            raise InputError(
                f"RunResult: fallback tiers must be one of {FALLBACK_TIERS}, got "
                f"{sorted(set(tiers.tolist()) - set(FALLBACK_TIERS))}"
            )
        object.__setattr__(self, "low_confidence", low)
        object.__setattr__(self, "fallback", tiers)

    @property
    def n_low_confidence(self) -> int:
        """Number of low-confidence frames (all frames, contrasted ones included)."""
        return int(np.count_nonzero(self.low_confidence))

    @property
    def live_frames(self) -> np.ndarray:
        """Indices of the frames that are not contrasted."""
        live = np.ones(self.masks.shape[0], bool)
        live[list(self.contrast_frames)] = False
        return np.flatnonzero(live)




class _Kept:
    """Per-frame results of one method (roadmaps bit-packed: 1/8 of a bool stack)."""

    def __init__(self, n_frames: int, shape: tuple[int, int], n_corners: int) -> None:
        self.shape = shape
        self.packed: list[np.ndarray | None] = [None] * n_frames
        self.lost = np.zeros(n_frames, bool)
        self.low_confidence = np.zeros(n_frames, bool)
        self.fallback = [""] * n_frames
        self.ms = np.zeros(n_frames)
        self.flows = np.full((n_frames, n_corners, 2), np.nan, np.float32)

    def add(self, i: int, pred: Prediction) -> None:
        self.packed[i] = np.packbits(pred.mask)
        self.lost[i] = pred.lost
        self.low_confidence[i] = pred.low_confidence
        self.fallback[i] = pred.fallback
        self.ms[i] = pred.timings.total_ms
        if self.flows.shape[1]:
            self.flows[i] = pred.vascular_flow

    def masks(self) -> np.ndarray:
        h, w = self.shape
        out = np.zeros((len(self.packed), h, w), bool)
        for i, p in enumerate(self.packed):
            if p is not None:
                out[i] = np.unpackbits(p, count=h * w).reshape(h, w).view(bool)
        return out


class RunLoop:
    """Fit methods on a sequence's contrasted frames and predict all its frames.

    Parameters
    ----------
    frames : ndarray, shape (T, H, W)
        The whole sequence.
    reference : int
        Reference frame index; one of ``contrast_frames``.
    contrast_frames : sequence of int
        The contrasted (training) frames.
    mask : ndarray, shape (H, W), bool
        Vessel mask of the reference frame.
    methods : sequence of str
        Keys of :data:`mrc.methods.METHODS`, fitted and predicted in this order.
    config : MRCConfig, optional
        The paper's by default.
    fov_mask : ndarray, shape (H, W), bool, optional

    Examples
    --------
    >>> from mrc.phantom import make_phantom
    >>> ph = make_phantom(seed=0, n_frames=20, n_contrast=10)
    >>> loop = RunLoop(ph.frames, reference=ph.reference, contrast_frames=ph.contrast_frames,
    ...                mask=ph.reference_mask, methods=["mrc", "static"])
    >>> [name for name, _ in loop.fit()]
    ['mrc', 'static']
    >>> n = sum(1 for _ in loop.predict())
    >>> loop.result("mrc").masks.shape, n
    ((20, 512, 512), 20)
    """

    def __init__(
        self,
        frames: np.ndarray,
        *,
        reference: int,
        contrast_frames: Sequence[int],
        mask: np.ndarray,
        methods: Sequence[str] = ("mrc",),
        config: MRCConfig | None = None,
        fov_mask: np.ndarray | None = None,
    ) -> None:
        self.frames = frames
        self.reference, self.contrast_frames = validate_run_spec(
            frames.shape[0], reference, contrast_frames
        )
        self.mask = mask
        self.methods = list(dict.fromkeys(methods))
        self.config = config or MRCConfig.paper()
        self.fov_mask = fov_mask
        self.fitted: dict[str, Method] = {}
        self._kept: dict[str, _Kept] = {}
        live = np.ones(frames.shape[0], bool)
        live[list(self.contrast_frames)] = False
        self.live = live

    @property
    def live_frames(self) -> np.ndarray:
        """Indices of the frames outside the contrast phase."""
        return np.flatnonzero(self.live)

    def fit(self) -> Iterator[tuple[str, Method]]:
        """Fit each method in turn; yields ``(name, fitted method)`` as each is ready."""
        t, h, w = self.frames.shape
        for name in self.methods:
            comp = fit_method(
                name,
                self.frames,
                reference=self.reference,
                contrast_frames=self.contrast_frames,
                mask=self.mask,
                config=self.config,
                fov_mask=self.fov_mask,
            )
            self.fitted[name] = comp
            self._kept[name] = _Kept(t, (h, w), len(comp.vascular_corners))
            yield name, comp

    def predict(self) -> Iterator[tuple[int, dict[str, Prediction]]]:
        """Predict every frame with every fitted method; yields ``(index, {name: pred})``."""
        if not self.fitted:
            raise RuntimeError("RunLoop.predict: call fit() first")
        for i in range(self.frames.shape[0]):
            preds = {}
            for name, comp in self.fitted.items():
                pred = comp.predict(self.frames[i])
                self._kept[name].add(i, pred)
                preds[name] = pred
            yield i, preds

    def result(self, name: str) -> RunResult:
        """The :class:`RunResult` of one method (after :meth:`predict`)."""
        comp, kept = self.fitted[name], self._kept[name]
        return RunResult(
            masks=kept.masks(),
            lost=kept.lost.copy(),
            ms_per_frame=kept.ms.copy(),
            vascular_flows=kept.flows,
            vascular_corners=np.asarray(comp.vascular_corners, np.float32),
            reference=int(self.reference),
            contrast_frames=tuple(int(i) for i in self.contrast_frames),
            learning_time_s=float(comp.learning_time_s),
            method=name,
            config=self.config.to_dict(),
            low_confidence=kept.low_confidence.copy(),
            fallback=np.array(kept.fallback, _TIER_DTYPE),
            model_fallback=comp.model_fallback,
            model_note=comp.model_note,
        )

"""Pyramidal Lucas-Kanade tracking from the reference frame to any frame.

Convention: points are ``(x, y)`` pixels, origin top-left; flows go reference -> frame.
"""

from __future__ import annotations

import time
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from typing import Protocol

import cv2
import numpy as np

from mrc.config import MRCConfig
from mrc.engine.cancel import check_cancelled
from mrc.engine.checks import check_image, check_live_frame, check_shape
from mrc.engine.prediction import Prediction
from mrc.engine.window import IntensityWindow
from mrc.errors import InputError

__all__ = [
    "PointTracker",
    "ReferenceTracker",
    "TrackResult",
    "lk_parameters",
    "track_contrasted",
    "track_live",
]


@dataclass(frozen=True)
class TrackResult:
    """Points tracked from the reference frame into one frame.

    Attributes
    ----------
    points : ndarray, shape (N, 2), float32
        Positions in the frame, ``(x, y)``.
    flow : ndarray, shape (N, 2), float32
        ``points - reference_points``.
    tracked : ndarray, shape (N,), bool
        LK status 1, inside the image, and (when enabled) forward-backward error below
        ``config.fb_max_error``.
    fb_error : ndarray, shape (N,), float32 or None
        Forward-backward distance in pixels, when the check is enabled.
    """

    points: np.ndarray
    flow: np.ndarray
    tracked: np.ndarray
    fb_error: np.ndarray | None = None


def lk_parameters(config: MRCConfig) -> dict[str, object]:
    """Keyword arguments of ``cv2.calcOpticalFlowPyrLK`` from the ``lk_*`` parameters.

    Examples
    --------
    >>> lk_parameters(MRCConfig.paper())["winSize"]
    (21, 21)
    """
    return {
        "winSize": (config.lk_win_size, config.lk_win_size),
        "maxLevel": config.lk_max_level,
        "criteria": (
            cv2.TERM_CRITERIA_EPS | cv2.TERM_CRITERIA_COUNT,
            config.lk_max_iter,
            config.lk_epsilon,
        ),
    }


class PointTracker(Protocol):
    """What :func:`track_contrasted` needs of a tracker (LK here, DIS in the dense ablation).

    Attributes
    ----------
    warm_max_level : int or None
        Pyramid levels of a warm-started track of the contrasted frames; None when they
        are never warm-started (then ``track`` is called without ``initial`` or
        ``max_level``).
    live_warm_max_level : int or None
        The same for live frames (:func:`track_live`).
    live_warm_min_tracked : float
        Share of the warm-started live tracks below which :func:`track_live` tracks the
        whole frame again from scratch.
    warm_retry : bool
        Whether :func:`track_contrasted` tracks the points a warm start failed again from
        scratch.
    warm_from_reference : bool
        Whether the contrasted frames next to the reference start warm from the reference
        positions (else from scratch).
    """

    warm_max_level: int | None
    warm_retry: bool
    warm_from_reference: bool
    live_warm_max_level: int | None
    live_warm_min_tracked: float

    def track(
        self,
        frame: np.ndarray,
        points: np.ndarray,
        *,
        initial: np.ndarray | None = None,
        max_level: int | None = None,
        backward_from_step: bool = False,
    ) -> TrackResult:  # pragma: no cover - protocol
        """Track reference ``points`` ``(N, 2)`` into ``frame`` ``(H, W)`` uint8."""
        ...


class ReferenceTracker:
    """Track fixed reference points into frames with pyramidal Lucas-Kanade.

    Parameters
    ----------
    reference : ndarray, shape (H, W), uint8
        The reference frame I_r.
    config : MRCConfig, optional
        Uses the ``lk_*`` parameters and ``fb_max_error``.

    Notes
    -----
    OpenCV's C++ API can reuse a reference pyramid built once with
    ``buildOpticalFlowPyramid``, but its Python binding of ``calcOpticalFlowPyrLK`` accepts
    only single images (``InputArray``), so the reference pyramid is rebuilt inside each
    call. Measured with ``benchmarks/bench_engine.py``, building it costs about a tenth of
    the tracking time at 512x512.

    References
    ----------
    .. [1] J.-Y. Bouguet, "Pyramidal implementation of the Lucas Kanade feature tracker",
       Intel, 2001. Yang et al., Sec. III-B.

    Examples
    --------
    >>> rng = np.random.default_rng(0)
    >>> ref = cv2.GaussianBlur(rng.integers(0, 255, (128, 128)).astype(np.uint8), (0, 0), 2)
    >>> frame = np.roll(ref, 2, axis=1)  # 2 px to the right
    >>> pts = np.array([[64.0, 64.0]], np.float32)
    >>> res = ReferenceTracker(ref).track(frame, pts)
    >>> np.round(res.flow, 1).tolist()
    [[2.0, 0.0]]
    """

    def __init__(self, reference: np.ndarray, config: MRCConfig | None = None) -> None:
        check_image(reference, "reference", dtype=np.uint8)
        self.reference = reference
        self.config = config or MRCConfig.default()
        self._lk = lk_parameters(self.config)
        # One keyword set per pyramid depth, built once (no per-call dict).
        self._lk_by_level = {
            level: {**self._lk, "maxLevel": level}
            for level in {
                self.config.lk_max_level,
                self.config.lk_warm_max_level,
                self.config.lk_live_warm_max_level,
            }
        }

    @property
    def warm_max_level(self) -> int | None:
        """``config.lk_warm_max_level`` with ``config.lk_warm_start``, else None."""
        return self.config.lk_warm_max_level if self.config.lk_warm_start else None

    @property
    def warm_retry(self) -> bool:
        """``config.lk_warm_retry``: failed warm tracks of the contrasted frames start over."""
        return self.config.lk_warm_retry

    @property
    def warm_from_reference(self) -> bool:
        """``config.lk_warm_from_reference``: the reference's neighbours start warm."""
        return self.config.lk_warm_from_reference

    @property
    def live_warm_min_tracked(self) -> float:
        """``config.lk_live_warm_min_tracked``: below this share the frame starts cold."""
        return self.config.lk_live_warm_min_tracked

    @property
    def live_warm_max_level(self) -> int | None:
        """``config.lk_live_warm_max_level`` with ``config.lk_live_warm_start``, else None."""
        return self.config.lk_live_warm_max_level if self.config.lk_live_warm_start else None

    def track(
        self,
        frame: np.ndarray,
        points: np.ndarray,
        *,
        initial: np.ndarray | None = None,
        max_level: int | None = None,
        backward_from_step: bool = False,
    ) -> TrackResult:
        """Track reference ``points`` into ``frame``.

        Parameters
        ----------
        frame : ndarray, shape (H, W), uint8
            A frame of the same size as the reference.
        points : ndarray, shape (N, 2), float32
            Reference positions ``(x, y)``.
        initial : ndarray, shape (N, 2), float32, optional
            Initial guess of the positions in ``frame`` (e.g. the track in a neighbouring
            frame); LK then refines it (``OPTFLOW_USE_INITIAL_FLOW``).
        max_level : int, optional
            Pyramid levels for this call (default ``config.lk_max_level``); a good initial
            guess needs fewer.
        backward_from_step : bool
            With ``initial`` and the forward-backward check: the backward pass starts from
            the tracked positions moved back by the initial flow (``initial - points``),
            so it starts as far from its answer as the forward pass did. By default it
            starts at the reference points, its own answer, which lets tracks in flat
            texture pass the check (live warm start, :func:`track_live`, measured on the
            realistic phantom); the contrasted frames' warm start keeps the default.

        Returns
        -------
        TrackResult

        Convention
        ----------
        ``(x, y)`` pixels, origin top-left; ``flow = tracked - reference``.
        """
        check_image(frame, "frame", self.reference.shape, dtype=np.uint8)
        pts = _check_points32(points).reshape(-1, 1, 2)
        n = pts.shape[0]
        if n == 0:
            empty = np.empty((0, 2), np.float32)
            return TrackResult(empty, empty.copy(), np.zeros(0, bool))
        level = self.config.lk_max_level if max_level is None else int(max_level)
        lk = self._lk_by_level.get(level) or {**self._lk, "maxLevel": level}
        if initial is None:
            nxt, status, _ = cv2.calcOpticalFlowPyrLK(self.reference, frame, pts, None, **lk)
        else:
            guess = np.array(initial, dtype=np.float32).reshape(n, 1, 2)
            nxt, status, _ = cv2.calcOpticalFlowPyrLK(
                self.reference, frame, pts, guess, flags=cv2.OPTFLOW_USE_INITIAL_FLOW, **lk
            )
        nxt = nxt.reshape(n, 2)
        tracked = status.reshape(n).astype(bool)
        h, w = frame.shape
        tracked &= np.isfinite(nxt).all(axis=1)
        tracked &= (nxt[:, 0] >= 0) & (nxt[:, 0] <= w - 1) & (nxt[:, 1] >= 0) & (nxt[:, 1] <= h - 1)
        fb = None
        if self.config.fb_max_error is not None:
            if initial is None:
                back_guess = None
            elif backward_from_step:
                back_guess = nxt.reshape(-1, 1, 2) - (guess - pts)
            else:
                back_guess = pts.copy()
            back, status_b, _ = cv2.calcOpticalFlowPyrLK(
                frame,
                self.reference,
                nxt.reshape(-1, 1, 2),
                back_guess,
                flags=0 if initial is None else cv2.OPTFLOW_USE_INITIAL_FLOW,
                **lk,
            )
            fb = np.linalg.norm(back.reshape(n, 2) - pts.reshape(n, 2), axis=1).astype(np.float32)
            tracked &= status_b.reshape(n).astype(bool) & (fb < self.config.fb_max_error)
        flow = (nxt - pts.reshape(n, 2)).astype(np.float32)
        return TrackResult(points=nxt.astype(np.float32), flow=flow, tracked=tracked, fb_error=fb)


def track_contrasted(
    tracker: PointTracker,
    frames8: np.ndarray,
    reference: int,
    points: np.ndarray,
    *,
    first_pass: Mapping[int, TrackResult] | None = None,
) -> tuple[np.ndarray, np.ndarray]:
    """Track reference ``points`` into every contrasted frame (the training tracks).

    The frames are visited outwards from the reference. When the tracker warm-starts
    (:attr:`ReferenceTracker.warm_max_level`, from ``config.lk_warm_start``) each frame
    starts from its neighbour's tracks with that many pyramid levels, and the points that
    fail are tracked again from scratch (unless :attr:`ReferenceTracker.warm_retry` is
    False); the two frames next to the reference start from scratch, or from the reference
    positions with :attr:`ReferenceTracker.warm_from_reference`. Without the warm start
    every frame is tracked from scratch. The
    reference's own flow is zero and tracked by definition. MRC, GPR, CRD and the dense
    ablation all learn from these tracks.

    Parameters
    ----------
    tracker : PointTracker
        Built on ``frames8[reference]`` (:class:`ReferenceTracker` for Lucas-Kanade).
    frames8 : ndarray, shape (k, H, W), uint8
        The contrasted frames, windowed.
    reference : int
        Index of the reference frame in ``frames8``.
    points : ndarray, shape (N, 2), float32
        Reference positions ``(x, y)``.
    first_pass : mapping of int to TrackResult, keyword-only, optional
        Frames already tracked: the result of the first tracking call this function
        would make on that frame (from the neighbour's tracks, or from scratch), made by
        the same tracker on the same points; the retry of its failures still follows.
        :class:`mrc.engine.fb_threshold.FbProbe` gives those of the reference's
        neighbours (:meth:`~mrc.engine.fb_threshold.FbProbe.first_pass`), so the
        non-vascular tracks do not track them twice.

    Returns
    -------
    flows : ndarray, shape (k, N, 2), float32
        Reference -> frame.
    tracked : ndarray, shape (k, N), bool
        :attr:`TrackResult.tracked` of each frame (True at the reference).

    Raises
    ------
    mrc.engine.cancel.FitCancelled
        Inside :func:`mrc.engine.cancel.cancellable`, before a frame, once its check is
        true.

    Convention
    ----------
    ``(x, y)`` pixels, origin top-left; flows go reference -> frame.

    References
    ----------
    .. [1] Yang et al., Sec. III-B (tracking of the contrasted frames, Algorithm 1).

    Examples
    --------
    >>> rng = np.random.default_rng(0)
    >>> ref = cv2.GaussianBlur(rng.integers(0, 255, (128, 128)).astype(np.uint8), (0, 0), 2)
    >>> frames = np.stack([ref, np.roll(ref, 1, axis=1), np.roll(ref, 2, axis=1)])
    >>> flows, ok = track_contrasted(ReferenceTracker(ref), frames, 0, [[64.0, 64.0]])
    >>> np.round(flows[:, 0, 0], 1).tolist(), bool(ok.all())
    ([0.0, 1.0, 2.0], True)
    """
    pts = _check_points32(points)
    k = frames8.shape[0]
    flows = np.zeros((k, len(pts), 2), np.float32)
    tracked = np.ones((k, len(pts)), bool)
    warm = tracker.warm_max_level
    from_reference = warm is not None and tracker.warm_from_reference
    known = {} if first_pass is None else first_pass
    for order in (range(reference + 1, k), range(reference - 1, -1, -1)):
        previous = pts if from_reference else None
        for m in order:
            check_cancelled()
            frame8 = np.ascontiguousarray(frames8[m])
            first = known.get(m)
            if first is not None and len(first.points) != len(pts):
                raise InputError(
                    f"track_contrasted: first_pass[{m}] has {len(first.points)} points, "
                    f"expected {len(pts)} (the points given)"
                )
            if warm is not None and previous is not None:
                res = _warm_track(
                    tracker, frame8, pts, previous, warm, tracker.warm_retry, first=first
                )
            else:
                res = tracker.track(frame8, pts) if first is None else first
            flows[m], tracked[m] = res.flow, res.tracked
            previous = res.points
    return flows, tracked


def _check_points32(points: np.ndarray) -> np.ndarray:
    """Reference points ``(N, 2)`` as contiguous float32 (what OpenCV's LK takes)."""
    pts = check_shape(points, "points", (None, 2), layout="(N, 2)")
    return np.ascontiguousarray(pts, dtype=np.float32)


def track_live(
    tracker: PointTracker,
    frame8: np.ndarray,
    points: np.ndarray,
    previous: TrackResult | None = None,
) -> TrackResult:
    """Track reference ``points`` into a live frame, warm-started when the tracker says so.

    Every live frame is tracked from the reference (the paper's estimate: no drift). When
    ``tracker.live_warm_max_level`` is set (``config.lk_live_warm_start``) and the previous
    live frame's :class:`TrackResult` is given, the points it tracked start where it found
    them, with that many pyramid levels; with the forward-backward check the backward pass
    starts from the tracked positions moved back by the previous flow (as far from its
    answer as the forward pass: starting it at the reference points, its own answer, let
    tracks in flat texture pass the check and cost the robust preset 50 % MD on a realistic
    phantom). The points the previous frame lost and those the warm pass fails (LK
    status, the image border, the forward-backward check) are tracked from scratch with
    the full pyramid, as :func:`track_contrasted` does. When fewer than
    ``tracker.live_warm_min_tracked`` of the warm-started points pass (a sudden jump of
    the whole image), every point is tracked again from scratch instead.

    Parameters
    ----------
    tracker : PointTracker
    frame8 : ndarray, shape (H, W), uint8
        The live frame, windowed.
    points : ndarray, shape (N, 2), float32
        Reference positions ``(x, y)``.
    previous : TrackResult, optional
        The previous live frame's tracks of the same points (None: cold).

    Returns
    -------
    TrackResult

    Convention
    ----------
    ``(x, y)`` pixels, origin top-left; flows go reference -> frame.

    Examples
    --------
    >>> rng = np.random.default_rng(0)
    >>> ref = cv2.GaussianBlur(rng.integers(0, 255, (128, 128)).astype(np.uint8), (0, 0), 2)
    >>> tracker = ReferenceTracker(ref, MRCConfig.paper().replace(lk_live_warm_start=True))
    >>> pts = np.array([[64.0, 64.0]], np.float32)
    >>> first = track_live(tracker, np.roll(ref, 2, axis=1), pts)           # cold
    >>> second = track_live(tracker, np.roll(ref, 3, axis=1), pts, first)   # warm
    >>> bool(np.abs(second.flow - [3.0, 0.0]).max() < 0.05), bool(second.tracked[0])
    (True, True)
    """
    level = tracker.live_warm_max_level
    if level is None or previous is None or len(previous.points) != len(points):
        return tracker.track(frame8, points)
    pts = _check_points32(points)
    warm = np.flatnonzero(previous.tracked)
    if warm.size == 0:
        return tracker.track(frame8, pts)
    res = tracker.track(
        frame8,
        pts[warm],
        initial=previous.points[warm],
        max_level=level,
        backward_from_step=True,
    )
    if res.tracked.mean() < tracker.live_warm_min_tracked:
        # A sudden jump: most warm tracks fail, and those that pass may have settled
        # on a wrong match that the next frames would start from. Start over.
        return tracker.track(frame8, pts)
    # Points the previous frame lost, and those the warm pass fails, start from scratch.
    retry = np.ones(len(pts), bool)
    retry[warm[res.tracked]] = False
    return _merge(res, warm, tracker.track(frame8, pts[retry]), np.flatnonzero(retry))


def _merge(
    first: TrackResult, first_idx: np.ndarray, second: TrackResult, second_idx: np.ndarray
) -> TrackResult:
    """One TrackResult of ``first`` at ``first_idx`` overwritten by ``second`` at ``second_idx``."""
    n = len(first_idx) + int(np.count_nonzero(~np.isin(second_idx, first_idx)))
    points = np.zeros((n, 2), np.float32)
    flow = np.zeros((n, 2), np.float32)
    tracked = np.zeros(n, bool)
    has_fb = first.fb_error is not None and second.fb_error is not None
    fb = np.full(n, np.inf, np.float32) if has_fb else None
    for res, idx in ((first, first_idx), (second, second_idx)):
        points[idx], flow[idx], tracked[idx] = res.points, res.flow, res.tracked
        if fb is not None:
            fb[idx] = res.fb_error
    return TrackResult(points=points, flow=flow, tracked=tracked, fb_error=fb)


def _warm_track(
    tracker: PointTracker,
    frame8: np.ndarray,
    points: np.ndarray,
    initial: np.ndarray,
    max_level: int,
    retry: bool = True,
    first: TrackResult | None = None,
) -> TrackResult:
    """Track from ``initial`` positions (N, 2); with ``retry`` the failures start over.

    ``first``: that warm call's result, already made (then it is not tracked again).
    """
    res = (
        tracker.track(frame8, points, initial=initial, max_level=max_level)
        if first is None
        else first
    )
    failed = np.flatnonzero(~res.tracked)
    if not retry or failed.size == 0:
        return res
    return _merge(res, np.arange(len(points)), tracker.track(frame8, points[failed]), failed)


class LiveCornerTracking:
    """``predict`` of the methods that track their non-vascular corners into a live frame.

    MRC, GPR and the dense ablation (through MRC): the frame is checked against the
    reference size and windowed, the reference's non-vascular corners are tracked into it,
    and ``predict_from_flow(flow, tracked, track_ms=..., t_start=...)`` makes the roadmap.
    A subclass provides ``window``, ``reference_mask``, ``nonvascular_corners``, the
    tracker ``_tracker`` and ``predict_from_flow``.

    With ``config.lk_live_warm_start`` (not in the paper; on in the robust preset, the
    default; the tracker's ``live_warm_max_level``) the tracks of the last predicted frame
    are kept as state and the next frame's tracking starts from them
    (:func:`~mrc.engine.tracking.track_live`):
    ``predict`` then depends on the order of the frames it is given (predict them in
    acquisition order). The first frame, a frame after a lost one and a frame after
    :meth:`reset_live_tracking` start cold. Without the option ``predict`` keeps no state.
    """

    window: IntensityWindow
    reference_mask: np.ndarray
    nonvascular_corners: np.ndarray
    _tracker: PointTracker
    predict_from_flow: Callable[..., Prediction]
    _live_previous: TrackResult | None = None
    #: Whether ``predict_from_flow`` takes the windowed live frame (``frame8=``).
    _uses_live_image = False

    def predict(self, frame: np.ndarray) -> Prediction:
        """Roadmap of a live frame ``(H, W)``, the dtype family of the contrasted frames."""
        t0 = time.perf_counter()
        frame8 = check_live_frame(frame, self.reference_mask.shape, self.window)
        warm = getattr(self._tracker, "live_warm_max_level", None) is not None
        res = track_live(
            self._tracker, frame8, self.nonvascular_corners, self._live_previous if warm else None
        )
        t1 = time.perf_counter()
        image = {"frame8": frame8} if self._uses_live_image else {}
        pred = self.predict_from_flow(
            res.flow, res.tracked, track_ms=(t1 - t0) * 1e3, t_start=t0, **image
        )
        if warm:
            self._live_previous = None if pred.lost else res
        return pred

    def reset_live_tracking(self) -> None:
        """Forget the previous live frame: the next :meth:`predict` tracks it cold.

        Only matters with ``config.lk_live_warm_start`` (e.g. before jumping to a frame
        that does not follow the last one predicted).
        """
        self._live_previous = None

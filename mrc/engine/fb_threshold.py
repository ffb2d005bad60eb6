"""The run's forward-backward threshold, measured on the reference's neighbours.

The robust preset's forward-backward check (:class:`mrc.engine.tracking.ReferenceTracker`)
drops a track whose return to its start misses by more than a threshold. Real cines are
noisier than the phantom, so the threshold follows the run: the reference's corners are
tracked into its two neighbouring contrasted frames with no check, and the median
forward-backward error there, scaled, is the run's threshold (``MRCConfig.fb_noise_scale``).
Those tracks are kept (:class:`FbProbe`) so that the learning does not track them twice.

Convention: points are ``(x, y)`` pixels, origin top-left; flows go reference -> frame.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import cv2  # noqa: F401 - the doctests use it
import numpy as np

from mrc.config import MRCConfig
from mrc.engine.checks import check_shape
from mrc.engine.tracking import ReferenceTracker, TrackResult

__all__ = ["FbProbe", "fb_threshold_of_run", "probe_fb_threshold"]


@dataclass(frozen=True)
class FbProbe:
    """The run's forward-backward threshold and the neighbour tracks it was measured on.

    Made by :func:`probe_fb_threshold`.

    Attributes
    ----------
    threshold : float or None
        The threshold to use, pixels (see :func:`fb_threshold_of_run`).
    noise : float
        The median forward-backward error measured, pixels; NaN when not measured.
    tracks : dict of int to TrackResult
        The probe's tracks of the reference's neighbours, by index in the contrasted
        frames, with no forward-backward threshold (empty when nothing was tracked).
    """

    threshold: float | None
    noise: float
    tracks: dict[int, TrackResult] = field(default_factory=dict)

    def first_pass(self, fb_max_error: float | None) -> dict[int, TrackResult]:
        """The probe's tracks as a tracker checking ``fb_max_error`` would have made them.

        The probe tracks the neighbours exactly as :func:`track_contrasted`'s first call
        on them does, with an infinite threshold; ``tracked`` is narrowed to
        ``fb_error < fb_max_error`` here (the other conditions are the same), bit for bit
        what that call gives. Pass the result as ``track_contrasted(first_pass=...)``
        with a tracker on the same reference, config and points.

        Parameters
        ----------
        fb_max_error : float or None
            The tracker's ``config.fb_max_error``; None (no check) gives no tracks, since
            a tracker without the check makes no backward pass.
        """
        if fb_max_error is None:
            return {}
        out = {}
        for m, res in self.tracks.items():
            assert res.fb_error is not None
            tracked = res.tracked & (res.fb_error < fb_max_error)
            out[m] = TrackResult(res.points, res.flow, tracked, res.fb_error)
        return out


def fb_threshold_of_run(
    reference8: np.ndarray,
    frames8: np.ndarray,
    reference: int,
    points: np.ndarray,
    config: MRCConfig,
) -> tuple[float | None, float]:
    """The forward-backward threshold of a run, from its tracking noise.

    Not in the paper (``config.fb_noise_scale``). ``points`` are tracked from the
    reference into its neighbouring contrasted frames (``reference - 1`` and
    ``reference + 1`` where they exist) the way :func:`track_contrasted` tracks them
    there, with no forward-backward threshold; the median forward-backward error of the
    tracks with LK status 1 is the run's tracking noise (the motion between neighbouring
    frames is small, so it measures the image noise, texture and compression through
    Lucas-Kanade). The threshold is ``fb_noise_scale`` times that noise, at most
    ``fb_noise_max_px``, and never below ``fb_max_error``. :func:`probe_fb_threshold`
    does the same and also keeps those tracks.

    Parameters
    ----------
    reference8 : ndarray, shape (H, W), uint8
    frames8 : ndarray, shape (k, H, W), uint8
        The contrasted frames, windowed.
    reference : int
        Index of the reference in ``frames8``.
    points : ndarray, shape (N, 2), float32
        Reference positions ``(x, y)`` (the non-vascular corners).
    config : MRCConfig

    Returns
    -------
    threshold : float or None
        The threshold to use, pixels: ``config.fb_max_error`` unchanged when
        ``fb_noise_scale`` or ``fb_max_error`` is None, or when nothing could be measured
        (a single contrasted frame, no track).
    noise : float
        The median forward-backward error measured, pixels; NaN when not measured.

    Examples
    --------
    >>> rng = np.random.default_rng(0)
    >>> ref = cv2.GaussianBlur(rng.integers(0, 255, (128, 128)).astype(np.uint8), (0, 0), 2)
    >>> frames = np.stack([ref, np.roll(ref, 1, axis=1)])
    >>> cfg = MRCConfig.robust().replace(fb_noise_scale=10.0)
    >>> thr, noise = fb_threshold_of_run(ref, frames, 0, [[64.0, 64.0]], cfg)
    >>> thr, bool(noise < 0.1)
    (1.0, True)
    """
    probe = probe_fb_threshold(reference8, frames8, reference, points, config)
    return probe.threshold, probe.noise


def probe_fb_threshold(
    reference8: np.ndarray,
    frames8: np.ndarray,
    reference: int,
    points: np.ndarray,
    config: MRCConfig,
) -> FbProbe:
    """:func:`fb_threshold_of_run`, with the neighbour tracks it measured the noise on.

    Not in the paper (``config.fb_noise_scale``). The tracks are those of
    :func:`track_contrasted`'s first call on the reference's neighbours, so the learning
    reuses them (:meth:`FbProbe.first_pass`) instead of tracking those frames twice.

    Parameters
    ----------
    reference8, frames8, reference, points, config
        As :func:`fb_threshold_of_run`.

    Returns
    -------
    FbProbe

    Examples
    --------
    >>> rng = np.random.default_rng(0)
    >>> ref = cv2.GaussianBlur(rng.integers(0, 255, (128, 128)).astype(np.uint8), (0, 0), 2)
    >>> frames = np.stack([ref, np.roll(ref, 1, axis=1)])
    >>> probe = probe_fb_threshold(ref, frames, 0, [[64.0, 64.0]], MRCConfig.robust())
    >>> probe.threshold, sorted(probe.tracks), bool(probe.first_pass(1.0)[1].tracked[0])
    (1.0, [1], True)
    """
    base = config.fb_max_error
    if base is None or config.fb_noise_scale is None:
        return FbProbe(base, float("nan"))
    pts = np.ascontiguousarray(check_shape(points, "points", (None, 2), layout="(N, 2)"),
                               dtype=np.float32)
    neighbours = [m for m in (reference - 1, reference + 1) if 0 <= m < frames8.shape[0]]
    if not neighbours or len(pts) == 0:
        return FbProbe(base, float("nan"))
    probe = ReferenceTracker(reference8, config.replace(fb_max_error=float("inf")))
    warm = probe.warm_max_level if probe.warm_from_reference else None
    tracks = {}
    for m in neighbours:
        frame8 = np.ascontiguousarray(frames8[m])
        if warm is None:
            tracks[m] = probe.track(frame8, pts)
        else:
            tracks[m] = probe.track(frame8, pts, initial=pts, max_level=warm)
    errors = []
    for res in tracks.values():
        assert res.fb_error is not None
        errors.append(res.fb_error[res.tracked])
    fb = np.concatenate(errors)
    if fb.size == 0:
        return FbProbe(base, float("nan"), tracks)
    noise = float(np.median(fb))
    threshold = max(base, min(config.fb_noise_scale * noise, config.fb_noise_max_px))
    return FbProbe(threshold, noise, tracks)

"""The gated method's roadmap library: one roadmap per contrasted frame over the heart cycle.

Not in the paper. :class:`RoadmapLibrary` holds, for every contrasted frame, where the
reference's vascular and non-vascular corners lie, its cardiac phase, how well its roadmap
was followed and what a live frame is matched on (tracks, thumbnails, the frames of the
dense correction). :class:`~mrc.engine.gated.GatedCompensator` builds it and draws from it
(docs/CARDIAC.md).

Convention: points are ``(x, y)`` pixels, origin top-left; flows go reference -> frame.
"""

from __future__ import annotations

import warnings
from dataclasses import dataclass
from functools import cached_property

import cv2
import numpy as np

from mrc.engine.cancel import check_cancelled

__all__ = ["RoadmapLibrary"]

# A library frame whose vascular corners were followed this well is preferred.
_GOOD_TRACKING = 0.85


def squared_distances(points: np.ndarray) -> np.ndarray:
    """Squared distances between all ``points`` (N, 2): (N, N) float64."""
    p = np.asarray(points, np.float64)
    return ((p[:, None] - p[None]) ** 2).sum(axis=2)


def smooth_tracks(points: np.ndarray, flows: np.ndarray, k: int = 8) -> np.ndarray:
    """Vascular tracks ``(k_frames, N_v, 2)`` with those that leave their neighbours dropped.

    The vessels move smoothly along their length: a track more than ``max(2 px, 30 %)``
    away from the median flow of its ``k`` nearest tracked neighbours in that frame has
    slipped (LK on a crossing, a faint branch) and is set to NaN (MRC fills it).
    """
    out = np.array(flows, np.float64)
    n = len(points)
    if n <= k:
        return out
    d2 = squared_distances(points)
    np.fill_diagonal(d2, np.inf)
    near = np.argsort(d2, axis=1)[:, :k]
    for f in out:
        with np.errstate(invalid="ignore"), warnings.catch_warnings():
            warnings.simplefilter("ignore", RuntimeWarning)  # all neighbours lost: NaN
            nb = np.nanmedian(f[near], axis=1)
        dev = np.linalg.norm(f - nb, axis=1)
        tol = np.maximum(2.0, 0.3 * np.linalg.norm(nb, axis=1))
        f[np.isfinite(dev) & (dev > tol)] = np.nan
    return out


def tree_box(
    tree: np.ndarray, positions: np.ndarray, margin: int | None
) -> tuple[int, int, int, int]:
    """``(x0, y0, x1, y1)``: the box holding ``tree`` (H, W) and every corner position
    ``(k, N, 2)`` (NaN ignored), widened by ``margin`` px and clipped (the frame: None)."""
    h, w = tree.shape
    if margin is None:
        return 0, 0, w, h
    ys, xs = np.nonzero(tree)
    p = positions.reshape(-1, 2)
    p = p[np.isfinite(p).all(axis=1)]
    x = np.concatenate([xs, p[:, 0]]) if xs.size else p[:, 0]
    y = np.concatenate([ys, p[:, 1]]) if ys.size else p[:, 1]
    if not x.size:
        return 0, 0, w, h
    m = int(margin)
    x0, x1 = max(0, int(np.floor(x.min())) - m), min(w, int(np.ceil(x.max())) + 1 + m)
    y0, y1 = max(0, int(np.floor(y.min())) - m), min(h, int(np.ceil(y.max())) + 1 + m)
    return x0, y0, x1, y1


def _medians(values: np.ndarray, counts: np.ndarray) -> np.ndarray:
    """Median over axis 1 of ``values`` (c, N) or (c, N, 2) of each row's ``counts[i]``
    finite values, the others NaN: what ``np.median`` gives on each row's finite values
    (the middle one, or the mean of the middle two), for all rows in one sort. A median
    of zero may differ from ``np.median``'s in its sign only."""
    s = np.sort(values, axis=1)  # NaN last
    i = np.arange(len(counts))
    return (s[i, (counts - 1) // 2] + s[i, counts // 2]) / 2


def thumbnail(frame8: np.ndarray, side: int, keep: np.ndarray) -> np.ndarray:
    """Zero-mean, unit-norm thumbnail of a frame, zero where ``keep`` (side x side) is False."""
    t = cv2.resize(frame8, (side, side), interpolation=cv2.INTER_AREA).astype(np.float32)
    t = np.where(keep, t - t[keep].mean(), 0.0)
    n = float(np.linalg.norm(t))
    return (t / n if n > 0 else t).astype(np.float32)


@dataclass(frozen=True)
class RoadmapLibrary:
    """One roadmap per contrasted frame, and what matches a live frame to one of them.

    The roadmap of library frame ``j`` is :attr:`tree` carried by :attr:`vascular_flows`
    ``[j]``; it is drawn when a live frame is matched to ``j`` (moved on to that frame).

    Attributes
    ----------
    tree : ndarray, shape (H, W), bool
        The vessels of the reference frame: the mask the method was given (MRC's reference
        mask, mapped by MRC's own mask mapper).
    reference : int
        Position of the reference among the contrasted frames.
    vascular_flows : ndarray, shape (k, N_v, 2), float64
        Where each vascular corner lies in each contrasted frame, reference -> frame: its
        training track, or MRC's prediction for that frame where the track failed (NaN
        where neither exists).
    nonvascular_flows : ndarray, shape (k, N_n, 2), float64
        Non-vascular training tracks (NaN where not tracked).
    mrc_flows : ndarray, shape (k, N_v, 2), float64
        MRC's prediction of each vascular corner from frame ``j``'s non-vascular tracks
        (NaN where MRC predicts none): the baseline of the ``"mrc"`` correction.
    phase : ndarray, shape (k,), float64
        Cardiac phase of each contrasted frame in [0, 1) (NaN when unknown).
    quality : ndarray, shape (k,), float64
        Share of the vascular corners whose track in that frame is kept (tracked and
        consistent with its neighbours): how well its roadmap was followed.
    thumbnails : ndarray, shape (k, s, s), float32
        Normalised thumbnails outside the vessels (the image tier).
    keep : ndarray, shape (s, s), bool
        Where the thumbnails are compared (inside the field of view, away from vessels).
    frames8 : ndarray, shape (k, h, w), uint8, optional
        The contrasted frames in the display window, cropped to :attr:`flow_box`: the
        source of the ``"dis"`` correction's flow (None for the other corrections).
    own : ndarray, shape (k, H, W), bool, optional
        Each library frame's own vessels beyond the carried tree
        (:attr:`GatingConfig.own_vessels`; None when off).
    flow_box : tuple of int, optional
        ``(x0, y0, x1, y1)``, end exclusive: where the dense flow is computed
        (:attr:`GatingConfig.flow_margin`); None: the whole frame.
    """

    tree: np.ndarray
    reference: int
    vascular_flows: np.ndarray
    nonvascular_flows: np.ndarray
    mrc_flows: np.ndarray
    phase: np.ndarray
    quality: np.ndarray
    thumbnails: np.ndarray
    keep: np.ndarray
    frames8: np.ndarray | None = None
    own: np.ndarray | None = None
    flow_box: tuple[int, int, int, int] | None = None

    @property
    def size(self) -> int:
        """Number of library frames ``k``."""
        return int(self.vascular_flows.shape[0])

    @cached_property
    def has_phase(self) -> bool:
        """Whether the library frames have a cardiac phase."""
        return bool(np.isfinite(self.phase).any())

    def candidates(self, phase: float | None, window: float) -> np.ndarray:
        """Library frames within ``window`` of ``phase`` (all when the phase is unknown)."""
        if phase is None or not np.isfinite(phase) or not self.has_phase:
            return np.arange(self.size)
        d = np.abs(self.phase - float(phase)) % 1.0
        d = np.where(np.isfinite(d), np.minimum(d, 1.0 - d), np.inf)
        near = np.flatnonzero(d <= window + 1e-9)
        if not near.size:
            return np.array([int(np.argmin(d))])
        # Of the frames of that phase, those whose roadmap was followed well.
        good = self.quality[near] >= min(_GOOD_TRACKING, float(self.quality[near].max()))
        return near[good]

    def match_tracks(
        self, flow: np.ndarray, tracked: np.ndarray, candidates: np.ndarray, min_tracked: int
    ) -> tuple[int, np.ndarray, int] | None:
        """The candidate whose non-vascular corners lie most alike, up to a common shift.

        Returns
        -------
        (j, shift, n) or None
            Library frame, the median residual shift ``(dx, dy)`` from it to the live frame
            and the corners it was measured on; None when no candidate shares
            ``min_tracked`` tracked corners with the live frame.
        """
        # NaN in both coordinates where a corner is not tracked (live frame) or has no
        # track (library frame): the residual is finite exactly on the shared corners.
        live_ok = tracked & np.isfinite(flow).all(axis=1)
        live = np.where(live_ok[:, None], flow, np.nan)
        ok = live_ok & self._nonvascular_ok[candidates]  # (c, Nn)
        n = ok.sum(axis=1)
        rows = np.flatnonzero(n >= min_tracked)
        if not rows.size:
            return None
        # Each usable candidate's medians over its shared corners, all candidates at once.
        resid = live - self._nonvascular_nan[candidates[rows]]  # (u, Nn, 2)
        counts = n[rows]
        shift = _medians(resid, counts)
        if rows.size == 1:
            # One usable candidate: it is the match, and only its shift is needed.
            return int(candidates[rows[0]]), shift[0].astype(np.float64), int(counts[0])
        d = resid - shift[:, None]
        cost = _medians(np.sqrt(d[..., 0] * d[..., 0] + d[..., 1] * d[..., 1]), counts)
        best = int(np.argmin(cost))
        return int(candidates[rows[best]]), shift[best].astype(np.float64), int(counts[best])

    @cached_property
    def _nonvascular_ok(self) -> np.ndarray:
        """Where :attr:`nonvascular_flows` has both coordinates: (k, N_n) bool."""
        return np.isfinite(self.nonvascular_flows).all(axis=2)

    @cached_property
    def _nonvascular_nan(self) -> np.ndarray:
        """:attr:`nonvascular_flows`, NaN in both coordinates where either is."""
        return np.where(self._nonvascular_ok[..., None], self.nonvascular_flows, np.nan)

    def match_image(self, frame8: np.ndarray, candidates: np.ndarray) -> int:
        """The candidate whose thumbnail outside the vessels correlates best."""
        t = thumbnail(frame8, self.keep.shape[0], self.keep)
        score = np.tensordot(self.thumbnails[candidates], t, axes=([1, 2], [0, 1]))
        return int(candidates[int(np.argmax(score))])


# Black top-hat radius (px at 512x512) of the "vessel-dis" library flow: the vessels kept,
# the background texture (ribs, lung, the spine's edges) removed.
_VESSEL_TOPHAT_512 = 6


def vessel_flows(frames8: np.ndarray, reference: int, points: np.ndarray) -> np.ndarray:
    """Motion of ``points`` (N, 2) from frame ``reference`` to every frame ``(k, H, W)``
    (uint8): the DIS flow between the frames' black top-hats, which keep what is darker
    than its surroundings and thinner than the top-hat's disk (the vessels, the catheter)
    and remove the background texture, read bilinearly at the points. Returns (k, N, 2)
    float64, zero for the reference."""
    h, w = frames8.shape[1:]
    r = max(2, round(_VESSEL_TOPHAT_512 * max(h, w) / 512))
    disk = cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (2 * r + 1, 2 * r + 1))

    def tophat(f: np.ndarray) -> np.ndarray:
        t = cv2.GaussianBlur(cv2.morphologyEx(f, cv2.MORPH_BLACKHAT, disk).astype(np.float32),
                             (0, 0), 1.0)
        return cv2.normalize(t, None, 0, 255, cv2.NORM_MINMAX).astype(np.uint8)

    dis = cv2.DISOpticalFlow_create(cv2.DISOPTICAL_FLOW_PRESET_MEDIUM)
    ref = tophat(frames8[reference])
    x = np.asarray(points[:, 0], np.float32)[None]
    y = np.asarray(points[:, 1], np.float32)[None]
    out = np.zeros((frames8.shape[0], len(points), 2))
    for j, frame in enumerate(frames8):
        if j == reference:
            continue
        check_cancelled()
        flow = dis.calc(ref, tophat(frame), None)
        out[j] = np.stack([cv2.remap(flow[..., c], x, y, cv2.INTER_LINEAR,
                                     borderMode=cv2.BORDER_REPLICATE)[0] for c in (0, 1)],
                          axis=1)
    return out

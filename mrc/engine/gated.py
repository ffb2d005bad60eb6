"""The cardiac-gated roadmap: a library of roadmaps over the heart cycle, corrected by MRC.

Not in the paper. The paper models breathing only; a coronary cine also beats with the
heart, and the vessels' cardiac motion is not a linear function of the motion of what
surrounds them over a few contrasted frames. The commercial dynamic coronary roadmap
answers it with a library: one roadmap per contrasted frame over (at least) one heart
cycle, the live frame given the roadmap of its cardiac phase, shifted by what moved since
(breathing, table). :class:`GatedCompensator` is that method built on MRC's own tracks:

1. **Learning.** MRC is fitted on the contrasted frames
   (:class:`~mrc.engine.compensator.Compensator`). Its training tracks give, for every
   contrasted frame ``j``, where the reference's vascular corners lie in that frame (they
   are tracked on visible vessels; a track that leaves its neighbours is dropped and MRC's
   prediction for that frame fills it) and where its non-vascular corners lie. The
   roadmap of frame ``j`` is the reference mask carried there by those positions.
2. **Live frame.** The non-vascular corners are tracked from the reference into the frame
   (as MRC does). Among the library frames of the live frame's cardiac phase (all of them
   when the phase is unknown), the one whose non-vascular corners lie most alike, up to a
   common shift, is chosen. In the same phase, what moved since is the breathing and the
   table: the dense optical flow from that library frame to the live frame (DIS, the
   default ``GatingConfig.correction="dis"``), or the difference of MRC's predictions of
   each vascular corner from the two frames' tracks (``"mrc"``), moves the library
   frame's roadmap. With ``GatingConfig.min_quality`` above 0, a library frame whose
   roadmap was followed badly gives way to MRC's own prediction.
3. **MRC first where its model holds.** When MRC's model predicts most of the tree's
   vascular corners (``GatingConfig.mrc_share``: each has a non-vascular partner at
   Pearson > 0.9 over the contrasted frames, beat included), the surroundings carry the
   vessels' whole motion and MRC follows the beat itself: each live frame takes MRC's own
   prediction, and the library serves the frames MRC loses or predicts only by a fallback
   tier.
4. **Tiers.** A frame still gets a roadmap, marked low-confidence, when the correction
   has nothing to move it by (``fallback="shift"``, with ``"mrc"`` only: moved by the
   median shift of the non-vascular corners) or its non-vascular tracking is too thin
   (the library frame of its cardiac phase, ``fallback="phase"``, or with no phase the
   one that looks most alike outside the vessels, ``fallback="image"``, neither moved).
   A frame is lost only when nothing at all predicts it.

Convention: points are ``(x, y)`` pixels, origin top-left; flows go reference -> frame.

Examples
--------
>>> from mrc.phantom import make_phantom
>>> ph = make_phantom(seed=0, n_frames=24, n_contrast=10)
>>> gated = GatedCompensator.fit(ph.frames[:10], ph.reference, ph.reference_mask)
>>> pred = gated.predict(ph.frames[20])
>>> pred.mask.shape == ph.frames.shape[1:], pred.lost
(True, False)
"""

from __future__ import annotations

import logging
import time
from dataclasses import replace

import cv2
import numpy as np

from mrc._morphology import disk as _disk
from mrc.config import MRCConfig
from mrc.engine.checks import check_live_frame, check_shape
from mrc.engine.compensator import Compensator, IntensityWindow, Prediction, StageTimings
from mrc.engine.gating import CORRECTIONS, LIBRARY_FLOWS, GatingConfig
from mrc.engine.library import (
    RoadmapLibrary,
    smooth_tracks,
    squared_distances,
    thumbnail,
    tree_box,
    vessel_flows,
)
from mrc.engine.own_vessels import own_vessels, splat_mask
from mrc.engine.tracking import track_live

__all__ = ["CORRECTIONS", "GATED_TIERS", "LIBRARY_FLOWS", "GatedCompensator", "GatingConfig",
           "RoadmapLibrary"]

#: Fallback tiers of the gated method, best first ("" the tracked library match).
GATED_TIERS = ("", "shift", "phase", "image")
_EMPTY = np.empty((0, 2), np.float32)

log = logging.getLogger(__name__)


class GatedCompensator:
    """Cardiac-gated roadmap library with MRC's tracks (module docstring).

    Use :meth:`fit`; the constructor is internal.

    Attributes
    ----------
    mrc : Compensator
        The MRC fitted on the same contrasted frames (its tracks and tracker).
    library : RoadmapLibrary
    gating : GatingConfig
    mrc_share : float
        Share of the tree's vascular corners that MRC's model predicts (0 when MRC's
        model fell back).
    """

    method_name = "gated"
    #: The run loop gives this method the cardiac phase of each frame (mrc.cardiac).
    uses_cardiac_phase = True

    def __init__(self, *, mrc: Compensator, library: RoadmapLibrary, gating: GatingConfig,
                 library_s: float) -> None:
        self.mrc = mrc
        self.library = library
        self.gating = gating
        predicted = np.isfinite(library.mrc_flows[library.reference]).all(axis=1)
        self.mrc_share = (
            float(predicted.mean()) if predicted.size and not mrc.model_fallback else 0.0
        )
        self._library_s = library_s
        self.config = mrc.config
        self.window: IntensityWindow = mrc.window
        self.reference_mask = mrc.reference_mask
        self.vascular_corners = mrc.vascular_corners
        self.nonvascular_corners = mrc.nonvascular_corners
        self.fov_mask = mrc.fov_mask
        self.training = mrc.training
        self.model = mrc.model
        sigma = 2.0 * float(mrc.config.warp_sigma_px)
        self._neighbour_weights = np.exp(
            -squared_distances(self.vascular_corners) / (2.0 * sigma**2)
        )
        # The library's tree is the reference mask: MRC's own mapper maps it.
        self._mapper = mrc._mapper
        self._dis: cv2.DISOpticalFlow | None = None  # made on first use (not picklable)
        self._flow: np.ndarray | None = None  # the last dense flow (library -> live frame)
        self._box_flow: np.ndarray | None = None  # the same in RoadmapLibrary.flow_box only
        # Where the dense flow is read, by library frame and box (_flow_samples).
        self._samples: dict[tuple, tuple[np.ndarray, np.ndarray]] = {}

    @property
    def follows_mrc(self) -> bool:
        """Whether live frames take MRC's own prediction first (:attr:`mrc_share` at least
        :attr:`GatingConfig.mrc_share`)."""
        limit = self.gating.mrc_share
        return limit is not None and self.mrc_share >= float(limit)

    @property
    def learning_time_s(self) -> float:
        """MRC's learning plus the library's roadmaps, seconds."""
        return self.mrc.learning_time_s + self._library_s

    @property
    def model_fallback(self) -> str:
        """MRC's model tier (the library does not depend on it)."""
        return self.mrc.model_fallback

    @property
    def model_note(self) -> str:
        """Why MRC's model fell back, or that MRC follows the beat (``""`` otherwise)."""
        if self.follows_mrc:
            return self.choice_note
        return self.mrc.model_note

    @property
    def choice_note(self) -> str:
        """Which of MRC and the library draws the live frames, and why (one sentence)."""
        share = f"MRC's model predicts {self.mrc_share:.0%} of the tree's vascular corners"
        if self.follows_mrc:
            return (
                f"{share} (at least GatingConfig.mrc_share {self.gating.mrc_share:g}): MRC's "
                "own prediction follows the beat; the library serves the frames MRC loses"
            )
        return f"{share}: the library over the heart cycle draws the live frames"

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
        frame_phase: np.ndarray | None = None,
        gating: GatingConfig | None = None,
    ) -> GatedCompensator:
        """Fit MRC on the contrasted frames and build the roadmap library.

        Parameters
        ----------
        contrast_frames, reference, mask, config, fov_mask, window
            As :meth:`mrc.engine.compensator.Compensator.fit`.
        frame_phase : ndarray, shape (k,), float, optional
            Cardiac phase of each contrasted frame in [0, 1) (:mod:`mrc.cardiac`); NaN or
            None when unknown (the library is then matched on the tracks alone).
        gating : GatingConfig, optional

        Returns
        -------
        GatedCompensator
        """
        gating = gating or GatingConfig()
        comp = Compensator.fit(
            contrast_frames, reference, mask, config, fov_mask=fov_mask, window=window
        )
        t0 = time.perf_counter()
        k = contrast_frames.shape[0]
        if frame_phase is None:
            phase = np.full(k, np.nan)
        else:
            phase = check_shape(
                np.asarray(frame_phase, np.float64), "frame_phase", (k,), layout=f"({k},)"
            ).copy()
        tr = comp.training
        nflows = np.where(tr.nonvascular_tracked[..., None], tr.nonvascular_flows, np.nan)
        mrc_flows = np.full((k, len(comp.vascular_corners), 2), np.nan)
        for j in range(k):
            pred = comp.predict_from_flow(
                tr.nonvascular_flows[j], tr.nonvascular_tracked[j], map_mask=False
            )
            if not pred.lost:
                mrc_flows[j] = pred.vascular_flow
        frames8 = comp.window.apply(contrast_frames)
        if gating.library_flow == "vessel-dis":
            vflows = vessel_flows(frames8, reference, comp.vascular_corners)
            quality = np.ones(k)
        else:
            vflows = smooth_tracks(
                comp.vascular_corners,
                np.where(tr.vascular_tracked[..., None], tr.vascular_flows, np.nan),
            )
            quality = (np.isfinite(vflows).all(axis=2).mean(axis=1) if vflows.shape[1]
                       else np.ones(k))
            quality[reference] = 1.0
            vflows = np.where(np.isfinite(vflows), vflows, mrc_flows)
            vflows[reference] = 0.0
        side = int(gating.thumbnail)
        away = cv2.dilate(comp.reference_mask.astype(np.uint8), _disk(12)) == 0
        if fov_mask is not None:
            away &= fov_mask
        keep = cv2.resize(away.astype(np.uint8), (side, side), interpolation=cv2.INTER_AREA) > 0
        if not keep.any():
            keep = np.ones((side, side), bool)
        dense = gating.correction == "dis"
        box = tree_box(comp.reference_mask, comp.vascular_corners[None] + vflows,
                        gating.flow_margin)
        own = None
        if gating.own_vessels and dense:
            trees = np.stack([
                comp.reference_mask if j == reference else
                comp._mapper(comp.vascular_corners, vflows[j].astype(np.float32))
                for j in range(k)
            ])
            own = own_vessels(frames8, trees, fov_mask=fov_mask)
        library = RoadmapLibrary(
            tree=comp.reference_mask,
            reference=int(reference),
            vascular_flows=vflows,
            nonvascular_flows=nflows,
            mrc_flows=mrc_flows,
            phase=phase,
            quality=quality,
            thumbnails=np.stack([thumbnail(f, side, keep) for f in frames8]),
            keep=keep,
            frames8=np.stack([
                _shrink(f[box[1]:box[3], box[0]:box[2]], gating.flow_scale) for f in frames8
            ]) if dense else None,
            own=own if own is not None and own.any() else None,
            flow_box=box,
        )
        gated = cls(mrc=comp, library=library, gating=gating,
                    library_s=time.perf_counter() - t0)
        log.info("gated: %s", gated.choice_note)
        return gated

    def reset_live_tracking(self) -> None:
        """Forget the previous live frame (MRC's warm-started live tracking)."""
        self.mrc.reset_live_tracking()

    def predict(self, frame: np.ndarray, *, phase: float | None = None) -> Prediction:
        """Roadmap of a live frame ``(H, W)``.

        Parameters
        ----------
        frame : ndarray, shape (H, W)
            The dtype family of the contrasted frames.
        phase : float, optional
            Its cardiac phase in [0, 1) (:mod:`mrc.cardiac`); None or NaN when unknown.

        Returns
        -------
        Prediction
            ``library_frame`` names the library roadmap used; ``fallback`` its tier
            (:data:`GATED_TIERS`), with ``low_confidence`` set for every tier but ``""``.
        """
        t0 = time.perf_counter()
        if self.follows_mrc:
            first = self.mrc.predict(frame)
            if not (first.lost or first.fallback):
                return replace(first, library_frame=-1)
            # MRC cannot predict this frame: the library and its tiers instead.
        frame8 = check_live_frame(frame, self.reference_mask.shape, self.window)
        mrc = self.mrc
        warm = getattr(mrc._tracker, "live_warm_max_level", None) is not None
        res = track_live(
            mrc._tracker, frame8, self.nonvascular_corners, mrc._live_previous if warm else None
        )
        t1 = time.perf_counter()
        lib, g = self.library, self.gating
        known = phase is not None and bool(np.isfinite(phase)) and lib.has_phase
        cand = lib.candidates(phase if known else None, g.phase_window)
        found = lib.match_tracks(res.flow, res.tracked, cand, g.min_tracked)
        n_tracked = int(np.count_nonzero(res.tracked))
        own: Prediction | None = None
        if found is not None:
            j, shift, n_used = found
            delta, tier, why, live = self._breathing(j, res.flow, res.tracked, shift, frame8)
            if not tier and lib.quality[j] < g.min_quality:
                # That phase's roadmap was not followed: MRC's own prediction instead
                # (the dense correction asks MRC only here, off the common path).
                if g.correction == "dis":
                    live = self.mrc.predict_from_flow(res.flow, res.tracked, map_mask=False)
                    live = None if live.lost or live.fallback else live
                own = live
        else:
            j = lib.match_image(frame8, cand)
            n_used, delta = 0, np.zeros((len(self.vascular_corners), 2))
            tier = "phase" if known else "image"
            source = (
                f"the cardiac phase {phase:.2f}" if known else "the most alike contrasted frame"
            )
            why = (f"roadmap of {source}, not moved: {n_tracked} non-vascular corners tracked "
                   f"(fewer than {g.min_tracked} shared with the library)")
        if warm:
            mrc._live_previous = res if found is not None else None
        t2 = time.perf_counter()
        if own is not None:
            j, vflow = -1, own.vascular_flow.astype(np.float32)
            mask = self._mapper(self.vascular_corners, vflow)
        else:
            vflow = (lib.vascular_flows[j] + delta).astype(np.float32)
            mask = self._map(j, vflow)
            if lib.own is not None and lib.own[j].any():
                # That frame's own vessels, by the same dense flow (unmoved on a tier).
                mask |= lib.own[j] if tier else splat_mask(
                    lib.own[j], self._full_flow(mask.shape))
        t3 = time.perf_counter()
        valid = np.isfinite(vflow).all(axis=1)
        norms = np.linalg.norm(vflow[valid], axis=1)
        return Prediction(
            mask=mask,
            vascular_points=(self.vascular_corners + vflow).astype(np.float32),
            vascular_flow=vflow,
            vascular_valid=valid,
            nonvascular_points=(self.nonvascular_corners + res.flow).astype(np.float32),
            nonvascular_flow=res.flow.astype(np.float32),
            nonvascular_tracked=res.tracked.copy(),
            failed_points=self.nonvascular_corners[~res.tracked].astype(np.float32),
            gof_rejected_pairs=np.empty((0, 2), np.int32),
            gof_rejected_points=_EMPTY,
            n_inlier_pairs=n_used,
            gof_rejection_rate=0.0,
            mean_displacement=float(norms.mean()) if norms.size else float("nan"),
            timings=StageTimings(
                track_ms=(t1 - t0) * 1e3,
                predict_ms=(t2 - t1) * 1e3,
                gof_ms=0.0,
                warp_ms=(t3 - t2) * 1e3,
                total_ms=(t3 - t0) * 1e3,
            ),
            low_confidence=bool(tier),
            fallback=tier,
            confidence_reason=why,
            library_frame=int(j),
            # MRC's own prediction in place of a badly followed library roadmap: its pairs'
            # spread, which the expected error reads (NaN otherwise).
            pair_spread_px=None if own is None else own.pair_spread_px,
        )

    def _breathing(
        self, j: int, flow: np.ndarray, tracked: np.ndarray, shift: np.ndarray,
        frame8: np.ndarray,
    ) -> tuple[np.ndarray, str, str, Prediction | None]:
        """Motion of each vascular corner from library frame ``j`` to the live frame.

        MRC's model predicts each vascular corner from the non-vascular corners, once from
        the live frame's tracks and once from frame ``j``'s: in the same cardiac phase the
        difference is the breathing and table motion between the two. Where MRC predicts
        no corner, the non-vascular corners' median residual ``shift`` moves it (tier
        ``"shift"`` when MRC predicts none at all). With the ``"dis"`` correction the
        motion is the dense flow from frame ``j`` to the live frame ``frame8`` instead
        (its own prediction: no tier). Returns the motion, the tier, why, and MRC's live
        prediction when the ``"mrc"`` correction made one of its own (None otherwise).
        """
        if self.gating.correction == "dis":
            return self._dense_motion(j, frame8), "", "", None
        nv = len(self.vascular_corners)
        delta = np.broadcast_to(shift, (nv, 2)).astype(np.float64)
        if self.gating.correction == "shift":
            return delta.copy(), "", "", None
        live = self.mrc.predict_from_flow(flow, tracked, map_mask=False)
        if live.lost or live.fallback:
            why = live.lost_reason if live.lost else f"{live.fallback} tier"
            return delta.copy(), "shift", (
                f"library roadmap moved by the median shift of the non-vascular corners: MRC's "
                f"model gives no prediction of its own ({why})"
            ), None
        d = live.vascular_flow.astype(np.float64) - self.library.mrc_flows[j]
        ok = np.isfinite(d).all(axis=1)
        if not ok.any():
            return delta.copy(), "shift", (
                "library roadmap moved by the median shift of the non-vascular corners: MRC "
                "predicts no vascular corner in both frames"
            ), None
        out = d
        if not ok.all():
            # Corners MRC does not predict move as their predicted neighbours do.
            w = self._neighbour_weights[~ok][:, ok]
            total = w.sum(axis=1)
            fill = np.where(total[:, None] > 1e-6, (w @ d[ok]) / np.maximum(total, 1e-12)[:, None],
                            shift)
            out = d.copy()
            out[~ok] = fill
        return out, "", "", live

    def _dense_motion(self, j: int, frame8: np.ndarray) -> np.ndarray:
        """DIS flow from library frame ``j`` to ``frame8`` at its vascular corners: (N_v, 2).

        Computed in :attr:`RoadmapLibrary.flow_box`, on the frames shrunk by
        :attr:`GatingConfig.flow_scale`, and read bilinearly where each corner lies in
        frame ``j`` (clipped to the box; a corner with no position there takes the
        reference's).
        """
        scale = self.gating.flow_scale
        if self._dis is None:
            self._dis = cv2.DISOpticalFlow_create(cv2.DISOPTICAL_FLOW_PRESET_FAST)
            # The same patches over the anatomy, on a grid of shrunk pixels.
            self._dis.setFinestScale(max(0, self._dis.getFinestScale() - (scale - 1)))
        x0, y0, x1, y1 = self._box(frame8.shape)
        live = _shrink(frame8[y0:y1, x0:x1], scale)
        flow = self._dis.calc(self.library.frames8[j], live, None)
        if scale != 1:
            flow *= scale
        self._box_flow = flow
        self._flow = None  # the whole frame's field, made only when asked (_full_flow)
        x, y = self._flow_samples(j, (x0, y0, x1, y1))
        out = np.empty((len(self.vascular_corners), 2))
        for c in (0, 1):
            out[:, c] = cv2.remap(flow[..., c], x, y, cv2.INTER_LINEAR,
                                  borderMode=cv2.BORDER_REPLICATE)[0]
        return out

    def _flow_samples(
        self, j: int, box: tuple[int, int, int, int]
    ) -> tuple[np.ndarray, np.ndarray]:
        """Where :meth:`_dense_motion` reads the flow for library frame ``j``: the maps
        ``(x, y)``, each (1, N_v) float32, in the shrunk box (the same at every frame)."""
        key = (j, box)
        if key not in self._samples:
            scale = self.gating.flow_scale
            x0, y0, x1, y1 = box
            at = self.vascular_corners + np.nan_to_num(self.library.vascular_flows[j])
            # A shrunk pixel u covers [scale * u, scale * (u + 1)): its centre is at
            # scale * u + (scale - 1) / 2 in the box.
            off = (scale - 1) / 2.0
            x = ((np.clip(at[:, 0] - x0, 0, x1 - x0 - 1) - off) / scale).astype(np.float32)
            y = ((np.clip(at[:, 1] - y0, 0, y1 - y0 - 1) - off) / scale).astype(np.float32)
            self._samples[key] = (x[None], y[None])
        return self._samples[key]

    def _box(self, shape: tuple[int, int]) -> tuple[int, int, int, int]:
        """The library's flow box, or the whole frame of ``shape`` (H, W)."""
        box = self.library.flow_box
        return (0, 0, shape[1], shape[0]) if box is None else box

    def _full_flow(self, shape: tuple[int, int]) -> np.ndarray:
        """The last dense flow (library frame -> live frame) on the whole frame (H, W, 2):
        zero outside :attr:`RoadmapLibrary.flow_box`."""
        if self._flow is None:
            x0, y0, x1, y1 = self._box(shape)
            box = self._box_flow
            if box.shape[:2] != (y1 - y0, x1 - x0):  # computed on shrunk frames
                box = cv2.resize(box, (x1 - x0, y1 - y0), interpolation=cv2.INTER_LINEAR)
            full = np.zeros((*shape, 2), np.float32)
            full[y0:y1, x0:x1] = box
            self._flow = full
        return self._flow

    def _map(self, j: int, vflow: np.ndarray) -> np.ndarray:
        """The library's whole roadmap carried to the live frame by the corners' flows."""
        if j == self.library.reference and not np.any(np.nan_to_num(vflow)):
            return self.library.tree.copy()
        return self._mapper(self.vascular_corners, vflow)


def _shrink(image: np.ndarray, scale: int) -> np.ndarray:
    """``image`` (h, w) shrunk by the integer ``scale`` (area averaging), contiguous."""
    if scale == 1:
        return np.ascontiguousarray(image)
    h, w = image.shape[:2]
    size = (max(1, w // scale), max(1, h // scale))
    return cv2.resize(np.ascontiguousarray(image), size, interpolation=cv2.INTER_AREA)

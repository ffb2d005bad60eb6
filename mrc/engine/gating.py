"""Parameters of the cardiac-gated method (:mod:`mrc.engine.gated`), not in the paper.

MRC's own parameters are in :class:`mrc.config.MRCConfig`; these say how the gated method
builds its roadmap library, picks a library frame and moves it to the live frame.
"""

from __future__ import annotations

from dataclasses import dataclass

from mrc.errors import InputError

__all__ = ["CORRECTIONS", "LIBRARY_FLOWS", "GatingConfig"]

#: How a library roadmap is moved to the live frame (GatingConfig.correction).
CORRECTIONS = ("dis", "mrc", "shift")
#: Where the library's roadmaps come from (GatingConfig.library_flow).
LIBRARY_FLOWS = ("tracks", "vessel-dis")


@dataclass(frozen=True)
class GatingConfig:
    """Parameters of the gated method (not in the paper; MRC's own are in MRCConfig).

    Attributes
    ----------
    min_tracked : int
        Fewest non-vascular corners tracked in both the live frame and a library frame
        for the tracked match; below it the frame falls to the phase or image tier.
    phase_window : float
        With a known cardiac phase, library frames within this fraction of the R-R
        interval of the live frame's phase are the candidates (the nearest one when none).
    correction : {"dis", "mrc", "shift"}
        How the library roadmap is moved to the live frame. ``"dis"`` (the default): by
        the dense optical flow (``cv2.DISOpticalFlow``, preset FAST) from the library
        frame to the live frame, read where each vascular corner lies in the library
        frame. The two frames are of one cardiac phase, so that flow is the breathing and
        table motion between them: smooth, and carried by the whole background. ``"mrc"``:
        by the difference of MRC's predictions of each vascular corner from the live
        frame's and the library frame's non-vascular tracks (the median shift where MRC
        predicts no corner). ``"shift"``: by the median shift of the non-vascular corners
        alone.
    thumbnail : int
        Side of the thumbnails of the image tier.
    min_quality : float
        A live frame matched to a library frame whose roadmap was followed on fewer than
        this share of the vascular corners (:attr:`RoadmapLibrary.quality`: early
        contrast, a phase where the tracks slipped) gets MRC's own prediction from the
        live frame instead (``library_frame`` -1). The default, 0, keeps every library
        roadmap: on every beating phantom family and on the shared RCA run a badly
        followed library roadmap still lies closer to the vessels than MRC's prediction
        (with 0.8, the RCA run's MD is 0.94x static's against 0.92x; on the beating
        phantoms whose texture breathes only, ``make_phantom(beating_tissue=False)``,
        0.41-0.98 mm against 0.38-0.63; docs/CARDIAC.md).
    own_vessels : bool
        Fuse each library roadmap with that frame's own vessels that the carried
        reference mask lacks (:func:`mrc.engine.own_vessels.own_vessels`: branches that
        filled after the first contrasted frame, connected to the tree and seen in the
        neighbouring frame too), moved to the live frame by the same dense flow. With the
        ``"dis"`` correction only (the other corrections have no flow field to move them).
        Off by default: on the shared RCA run it brings the roadmap closer to the vessels
        (0.86x against 0.92x the static MD) but adds parts the scoring segmentation does
        not hold (MD back 6.94 against 6.05 px, static 7.17); the beating phantoms have no
        branch that fills late (the same MD with and without it), and it triples the
        learning (docs/CARDIAC.md).
    library_flow : {"tracks", "vessel-dis"}
        Where each library frame's roadmap comes from. ``"tracks"`` (the default): the
        vascular corners' contrast-phase tracks (MRC's training tracks, the slipped ones
        dropped and filled by MRC's prediction). ``"vessel-dis"``: the dense optical flow
        (DIS, preset MEDIUM) from the reference to that frame computed on their black
        top-hats (radius 6 px at 512x512), which keep the vessels and remove the
        background texture, read at the vascular corners. Lucas-Kanade windows over a thin
        vessel hold mostly background; where the vessels move against it (the beat under
        a still chest) the tracks follow the background. On the beating phantoms whose
        texture breathes only the roadmaps' error falls from 2.44 to 1.15 px (mean over the
        contrasted frames, synthetic seed 0) and the live MD by 0.09-0.11 mm; where the
        texture beats with the vessels it is unchanged (docs/CARDIAC.md).
    flow_margin : int or None
        The ``"dis"`` correction's dense flow is computed only in the box that holds the
        tree in every library frame, widened by this many pixels on each side (clipped to
        the image; None: the whole frame). The flow is read at the vascular corners only,
        and the margin leaves the breathing room around them; the default (48 px) measures
        the same motion as the whole frame on the beating phantoms in under half the time
        (docs/CARDIAC.md). The library keeps its frames cropped to that box.
    flow_scale : {1, 2}
        The ``"dis"`` correction's dense flow is computed on the frames shrunk by this
        factor (area averaging), with DIS's finest scale lowered by as many octaves, so that
        its patches cover the same part of the anatomy and its flow the same grid as at
        full resolution, in about half the time. The default (2) draws the beating
        phantoms' roadmaps within 3 % of full resolution's and the shared RCA run's within
        1 % (docs/CARDIAC.md); 1 computes it at full resolution.
    mrc_share : float or None
        When MRC's model (the paper's, no fallback model) predicts at least this share of
        the tree's vascular corners, each live frame takes MRC's own prediction and the
        library serves only the frames MRC loses or predicts by a fallback tier
        (:attr:`GatedCompensator.follows_mrc`). A corner is predicted when a non-vascular
        corner moved with it at Pearson > ``MRCConfig.rho_th`` over the contrasted
        frames, beat included: where that holds for most of the tree, the surroundings
        carry the vessels' cardiac motion too (a liver run near the heart), and MRC's learnt
        relation follows it better than the library's dense flow, which measures the
        background's own motion. On 13 realistic beating phantoms (real hepatic tree and
        backgrounds, 72 and 100 bpm) MRC predicts 78-92 % of the corners and its MD is
        0.73x the library's (median); on 12 synthetic ones 54-80 %, the library's MD 0.71x
        MRC's (0.99x at 80 %); on the shared right-coronary run 32 %
        (``benchmarks/bench_mrc_share.py``). The default, 0.76, lies
        between the families (docs/CARDIAC.md). None: the library always.
    """

    min_tracked: int = 8
    phase_window: float = 0.1
    correction: str = "dis"
    thumbnail: int = 64
    min_quality: float = 0.0
    own_vessels: bool = False
    library_flow: str = "tracks"
    flow_margin: int | None = 48
    flow_scale: int = 2
    mrc_share: float | None = 0.76

    def __post_init__(self) -> None:
        if int(self.min_tracked) < 1:
            raise InputError(f"GatingConfig.min_tracked: expected >= 1, got {self.min_tracked}")
        if not 0.0 < float(self.phase_window) <= 0.5:
            raise InputError(
                f"GatingConfig.phase_window: expected a fraction in (0, 0.5], got "
                f"{self.phase_window}"
            )
        if not 0.0 <= float(self.min_quality) <= 1.0:
            raise InputError(
                f"GatingConfig.min_quality: expected a share in [0, 1], got {self.min_quality}"
            )
        if self.flow_margin is not None and int(self.flow_margin) < 0:
            raise InputError(
                f"GatingConfig.flow_margin: expected None or >= 0 pixels, got {self.flow_margin}"
            )
        if self.flow_scale not in (1, 2):
            raise InputError(
                f"GatingConfig.flow_scale: expected 1 or 2, got {self.flow_scale!r}"
            )
        if self.mrc_share is not None and not 0.0 <= float(self.mrc_share) <= 1.0:
            raise InputError(
                f"GatingConfig.mrc_share: expected None or a share in [0, 1], got "
                f"{self.mrc_share}"
            )
        if self.library_flow not in LIBRARY_FLOWS:
            raise InputError(
                f"GatingConfig.library_flow: expected one of {', '.join(LIBRARY_FLOWS)}, got "
                f"{self.library_flow!r}"
            )
        if self.correction not in CORRECTIONS:
            raise InputError(
                f"GatingConfig.correction: expected one of {', '.join(CORRECTIONS)}, got "
                f"{self.correction!r}"
            )

"""The app's preview recording: a loaded sequence before any run.

What the viewer shows between loading a sequence and running a method: the display frames
at ``/live/image`` on the ``frame`` timeline, the reference frame and its vessel mask
(``/reference/image``, ``/reference/vessel_mask``; a click on a vessel there keeps or drops
it), and the contrast energy of the automatic contrast phase with its threshold and the
chosen training frames (``/contrast/energy``, ``/contrast/threshold``,
``/contrast/contrasted``). The functions take plain arrays, not an app session, so the app's
session logic never has to be imported here.

Convention: frame indices are positions in the whole sequence; images ``[row, col]``.
"""

from __future__ import annotations

from collections.abc import Sequence

import cv2
import numpy as np
import rerun as rr
import rerun.blueprint as rrb

from mrc_viewer.record.entities import (
    LIVE_IMAGE,
    PREVIEW_CONTRASTED,
    PREVIEW_ENERGY,
    PREVIEW_THRESHOLD,
    REFERENCE_IMAGE,
    REFERENCE_MASK,
    ClassId,
    annotation_context,
)
from mrc_viewer.record.sinks import send_blueprint

__all__ = ["log_preview_frame", "log_preview_mask", "log_preview_setup", "preview_blueprint",
           "send_preview_blueprint"]

#: JPEG quality of the preview's frames (the preview is for choosing, not measuring).
PREVIEW_JPEG_QUALITY = 85


def preview_blueprint(shape: tuple[int, int], *, fps: float | None,
                      contrast_frames: Sequence[int]) -> rrb.Blueprint:
    """The preview's layout: the sequence, the reference with its mask, the contrast.

    ``shape`` ``(H, W)`` bounds the views to the image; the time panel plays at ``fps``
    (15 frames/s when unknown), paused, with the training frames selected.
    """
    h, w = shape
    cf = list(contrast_frames)
    bounds = rrb.VisualBounds2D(x_range=[-0.5, w - 0.5], y_range=[-0.5, h - 0.5])
    return rrb.Blueprint(
        rrb.Horizontal(
            rrb.Spatial2DView(origin="/live", name="sequence", visual_bounds=bounds),
            rrb.Vertical(
                rrb.Spatial2DView(origin="/reference", name="reference + mask (click a vessel)",
                                  visual_bounds=bounds),
                rrb.TimeSeriesView(origin="/contrast", name="contrast energy"),
            ),
            column_shares=[3, 2],
        ),
        rrb.TimePanel(timeline="frame", fps=fps or 15.0, play_state="paused",
                      loop_mode="off",
                      time_selection=rrb.components.AbsoluteTimeRange(min=cf[0], max=cf[-1])
                      if cf else None),
        collapse_panels=False,
    )


def send_preview_blueprint(rec: rr.RecordingStream, shape: tuple[int, int], *,
                           fps: float | None, contrast_frames: Sequence[int]) -> None:
    """Send :func:`preview_blueprint` into ``rec`` (through :func:`sinks.send_blueprint`)."""
    send_blueprint(rec, preview_blueprint(shape, fps=fps, contrast_frames=contrast_frames))


def log_preview_mask(rec: rr.RecordingStream, mask: np.ndarray) -> None:
    """The vessel mask (H, W) bool over the reference frame (static)."""
    rec.log(REFERENCE_MASK, rr.SegmentationImage(
        np.where(mask, ClassId.REFERENCE_VESSELS, 0).astype(np.uint8)), static=True)


def log_preview_setup(rec: rr.RecordingStream, *, reference_image: np.ndarray,
                      mask: np.ndarray | None, energy: np.ndarray, threshold: float,
                      contrast_frames: Sequence[int], fps: float | None) -> None:
    """Blueprint, reference image and mask, and the contrast series of the preview.

    ``reference_image`` (H, W) uint8 is the reference's display frame; ``energy`` (T,) the
    contrast energy of every frame (:attr:`mrc.auto.ContrastPhase.energy`) and
    ``threshold`` its threshold; ``contrast_frames`` the training frames, marked at the
    energy's maximum.
    """
    shape = reference_image.shape[:2]
    send_preview_blueprint(rec, shape, fps=fps, contrast_frames=contrast_frames)
    rec.log("/", annotation_context(), static=True)
    buf = cv2.imencode(".png", reference_image)[1]
    rec.log(REFERENCE_IMAGE, rr.EncodedImage(contents=buf.tobytes(), media_type="image/png"),
            static=True)
    if mask is not None:
        log_preview_mask(rec, mask)
    energy = np.asarray(energy, np.float64)
    n = energy.size
    idx = [rr.TimeColumn("frame", sequence=np.arange(n))]
    rec.log(PREVIEW_ENERGY, rr.SeriesLines(names="vesselness energy"), static=True)
    rec.log(PREVIEW_THRESHOLD, rr.SeriesLines(names="contrast threshold"), static=True)
    rec.log(PREVIEW_CONTRASTED, rr.SeriesPoints(names="training frame"), static=True)
    rec.send_columns(PREVIEW_ENERGY, indexes=idx, columns=rr.Scalars.columns(scalars=energy))
    rec.send_columns(PREVIEW_THRESHOLD, indexes=idx, columns=rr.Scalars.columns(
        scalars=np.full(n, float(threshold))))
    flag = np.zeros(n)
    flag[list(contrast_frames)] = float(np.max(energy))
    rec.send_columns(PREVIEW_CONTRASTED, indexes=idx,
                     columns=rr.Scalars.columns(scalars=np.where(flag > 0, flag, np.nan)))


def log_preview_frame(rec: rr.RecordingStream, frame: int, image: np.ndarray) -> None:
    """Display frame ``frame`` (H, W) uint8 at ``/live/image`` (JPEG)."""
    rec.set_time("frame", sequence=int(frame))
    rec.log(LIVE_IMAGE, rr.Image(image).compress(jpeg_quality=PREVIEW_JPEG_QUALITY))

"""Class ids and colours of roadmaps, masks and corners, shared by recordings and exports.

Rerun-free, so the PNG/MP4 exports (:mod:`mrc_viewer.display`) draw with the colours of the
recordings (:mod:`mrc_viewer.record.entities` builds its annotation context from
:data:`CLASSES`) without importing Rerun.
"""

from __future__ import annotations

__all__ = ["CLASSES", "ClassId"]


class ClassId:
    """Class ids of the annotation context (segmentation classes and point kinds)."""

    BACKGROUND = 0
    ROADMAP = 1
    TRUE_VESSELS = 2
    REFERENCE_VESSELS = 3
    LOW_CONFIDENCE_ROADMAP = 4
    VASCULAR = 10
    NONVASCULAR = 11
    FAILED = 12
    GOF_REJECTED = 13
    TRAINING_VASCULAR = 14
    TRAINING_NONVASCULAR = 15
    MODELLED = 16
    UNMODELLED = 17


#: (id, label, RGBA colour) of every class.
CLASSES: tuple[tuple[int, str, tuple[int, int, int, int]], ...] = (
    (ClassId.BACKGROUND, "background", (0, 0, 0, 0)),
    (ClassId.ROADMAP, "predicted roadmap", (255, 80, 40, 255)),
    (ClassId.TRUE_VESSELS, "true vessels (phantom)", (40, 220, 90, 255)),
    (ClassId.REFERENCE_VESSELS, "reference vessel mask", (40, 150, 255, 255)),
    (ClassId.LOW_CONFIDENCE_ROADMAP,
     "predicted roadmap, low confidence (fallback tier or expected error over the threshold)",
     (190, 90, 255, 255)),
    (ClassId.VASCULAR, "vascular corner (predicted)", (255, 190, 0, 255)),
    (ClassId.NONVASCULAR, "non-vascular corner (tracked)", (0, 220, 255, 255)),
    (ClassId.FAILED, "non-vascular corner (tracking failed)", (255, 0, 255, 255)),
    (ClassId.GOF_REJECTED, "pair prediction rejected by GOF", (255, 30, 30, 255)),
    (ClassId.TRAINING_VASCULAR, "vascular corner (training)", (255, 190, 0, 255)),
    (ClassId.TRAINING_NONVASCULAR, "non-vascular corner (training)", (0, 220, 255, 255)),
    (ClassId.MODELLED, "modelled vascular corner (radius ~ pairs)", (255, 190, 0, 255)),
    (ClassId.UNMODELLED, "unmodelled vascular corner", (160, 160, 160, 255)),
)

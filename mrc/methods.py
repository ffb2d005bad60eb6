"""Every compensation method behind one interface, and the registry of them by name.

MRC (:class:`~mrc.engine.compensator.Compensator`) and the baselines (:mod:`mrc.baselines`)
implement :class:`Method`; :data:`METHODS` maps each ``method_name`` to its class. The
registry is written out here, not filled by importing a package, so what is registered is
what this file says.

>>> sorted(METHODS)
['crd', 'dense', 'gated', 'gpr', 'mrc', 'static', 'wssd']
>>> get_method("mrc").method_name
'mrc'
"""

from __future__ import annotations

from typing import Any, Protocol, runtime_checkable

import numpy as np

from mrc.baselines import BASELINES
from mrc.config import MRCConfig
from mrc.engine.compensator import Compensator, IntensityWindow, Prediction
from mrc.engine.gated import GatedCompensator
from mrc.errors import UnsupportedMethodError

__all__ = ["AUTO_METHOD", "FILE_HEARTBEATS", "METHODS", "Method", "get_method", "resolve_method"]


@runtime_checkable
class Method(Protocol):
    """What every compensation method offers (MRC and the baselines).

    Attributes
    ----------
    method_name : str
        The registry key.
    learning_time_s : float
        Time spent fitting, seconds.
    reference_mask : ndarray, shape (H, W), bool
        The vessel mask of the reference frame it maps.
    vascular_corners : ndarray, shape (N_v, 2), float32
        Reference positions ``(x, y)`` of the points whose motion it predicts (``N_v = 0``
        for a method without points, such as the static roadmap).
    model_fallback : str
        ``""`` for the method as published; a fallback tier name when fitting fell back
        (MRC's ``"floor"`` or ``"affine"``).
    model_note : str
        Why the model fell back (``""`` otherwise).
    """

    method_name: str
    learning_time_s: float
    reference_mask: np.ndarray
    vascular_corners: np.ndarray
    model_fallback: str
    model_note: str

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
    ) -> Method:  # pragma: no cover - protocol
        """Learn on the contrasted frames ``(k, H, W)``; ``reference`` indexes them.

        The parameters are those of :meth:`mrc.engine.compensator.Compensator.fit`,
        documented there once; each baseline lists only its own additions. Inputs are
        checked by :func:`mrc.engine.checks.check_fit_inputs`.
        """
        ...

    def predict(self, frame: np.ndarray) -> Prediction:  # pragma: no cover - protocol
        """Roadmap of one live frame ``(H, W)``."""
        ...


#: Method classes by ``method_name``: MRC first, the cardiac-gated method, then the baselines.
METHODS: dict[str, type[Method]] = {
    "mrc": Compensator, "gated": GatedCompensator, **BASELINES
}


#: The method name that picks one per run (:func:`resolve_method`): the default of the CLIs.
AUTO_METHOD = "auto"
#: Heartbeat sources (:attr:`mrc.cardiac.CardiacPhase.source`) that ``auto`` gates on: the
#: file's R waves or ECG, or a beating phantom's. The image estimate alone does not.
FILE_HEARTBEATS = ("dicom-r-wave", "dicom-ecg", "phantom")


def resolve_method(name: str, heart: Any = None) -> tuple[str, str]:
    """The method a run uses, and why, for a name that may be ``"auto"``.

    ``"auto"`` picks the cardiac-gated method (``"gated"``) when the run's file times its
    heartbeat (``heart``, a :class:`mrc.cardiac.CardiacPhase` from R Wave Pointer, an ECG
    or a beating phantom: :data:`FILE_HEARTBEATS`) and MRC otherwise, also when the
    heartbeat is only estimated from the images (on the beating phantoms the gated library
    without a reliable phase is less accurate than MRC; docs/CARDIAC.md); any other name
    is checked and used as it is.

    Parameters
    ----------
    name : str
        ``"auto"`` or a key of :data:`METHODS`.
    heart : CardiacPhase, optional
        The run's cardiac phase (None: unknown, treated as no heartbeat).

    Returns
    -------
    (method, why) : (str, str)
        A key of :data:`METHODS` and one sentence for the user.

    Examples
    --------
    >>> resolve_method("auto")
    ('mrc', 'auto: mrc (no heartbeat found: the motion is taken to be breathing)')
    >>> resolve_method("static")[0]
    'static'
    """
    if name != AUTO_METHOD:
        get_method(name)
        return name, f"{name} (as asked)"
    if heart is not None and heart.has_heartbeat and heart.source in FILE_HEARTBEATS:
        return "gated", (
            f"auto: gated (the run beats with the heart: {heart.note}; a roadmap library over "
            "the heart cycle, moved by MRC)"
        )
    if heart is not None and heart.has_heartbeat:
        return "mrc", (
            f"auto: mrc ({heart.note}; the images alone do not time the beat reliably enough "
            "for the gated library: --method gated uses it anyway)"
        )
    why = "no heartbeat found" if heart is None else (heart.note or "no heartbeat found")
    return "mrc", f"auto: mrc ({why}: the motion is taken to be breathing)"


def get_method(name: str) -> type[Method]:
    """The class registered as ``name``, or UnsupportedMethodError naming the choices."""
    try:
        return METHODS[name]
    except (KeyError, TypeError):
        raise UnsupportedMethodError(
            f"method: unknown method {name!r}; expected {AUTO_METHOD!r} or one of "
            f"{', '.join(sorted(METHODS))}"
        ) from None

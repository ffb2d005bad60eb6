"""Every compensation method behind one interface, and the registry of them by name.

MRC (:class:`~mrc.engine.compensator.Compensator`) and the baselines (:mod:`mrc.baselines`)
implement :class:`Method`; :data:`METHODS` maps each ``method_name`` to its class. The
registry is written out here, not filled by importing a package, so what is registered is
what this file says.

>>> sorted(METHODS)
['crd', 'dense', 'gpr', 'mrc', 'static', 'wssd']
>>> get_method("mrc").method_name
'mrc'
"""

from __future__ import annotations

from typing import Protocol, runtime_checkable

import numpy as np

from mrc.baselines import BASELINES
from mrc.config import MRCConfig
from mrc.engine.compensator import Compensator, IntensityWindow, Prediction
from mrc.errors import UnsupportedMethodError

__all__ = ["METHODS", "Method", "get_method"]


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


#: Method classes by ``method_name``: MRC first, then the baselines.
METHODS: dict[str, type[Method]] = {"mrc": Compensator, **BASELINES}


def get_method(name: str) -> type[Method]:
    """The class registered as ``name``, or UnsupportedMethodError naming the choices."""
    try:
        return METHODS[name]
    except (KeyError, TypeError):
        raise UnsupportedMethodError(
            f"method: unknown method {name!r}; expected one of {', '.join(sorted(METHODS))}"
        ) from None

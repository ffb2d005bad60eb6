"""Every compensation method behind one interface, and the registry of them by name.

MRC (:class:`~mrc.engine.compensator.Compensator`) and the baselines (:mod:`mrc.baselines`)
implement :class:`Method`; :data:`METHODS` maps each ``method_name`` to its class. The
registry is written out here, not filled by importing a package, so what is registered is
what this file says. :data:`VARIANTS` names a method with a configuration (``mrc-robust``,
``dense-nogof``: the suite's rows) and :func:`parse_labels` is the one validator of method
names and labels.

>>> sorted(METHODS)
['crd', 'dense', 'gated', 'gpr', 'mrc', 'static', 'wssd']
>>> get_method("mrc").method_name
'mrc'
"""

from __future__ import annotations

from collections.abc import Iterable, Sequence
from dataclasses import dataclass
from typing import Any, Protocol, runtime_checkable

import numpy as np

from mrc.baselines import BASELINES
from mrc.config import MRCConfig
from mrc.engine.compensator import Compensator, IntensityWindow, Prediction
from mrc.engine.gated import GatedCompensator
from mrc.errors import InputError, UnsupportedMethodError

__all__ = [
    "ABLATION",
    "ALL_METHODS",
    "AUTO_METHOD",
    "DEFAULT_METHODS",
    "FILE_HEARTBEATS",
    "GATED_HEARTBEATS",
    "METHODS",
    "VARIANTS",
    "Method",
    "Variant",
    "get_method",
    "parse_labels",
    "resolve_method",
]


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
#: Heartbeat sources (:attr:`mrc.cardiac.CardiacPhase.source`) that the file times: its R
#: waves or ECG, or a beating phantom's.
FILE_HEARTBEATS = ("dicom-r-wave", "dicom-ecg", "phantom")
#: Heartbeat sources that ``auto`` gates on: the file's, and the estimate from the images
#: (on the shared RCA run read as a GIF, without its R waves, the gated library with the
#: image phase beats MRC; docs/CARDIAC.md).
GATED_HEARTBEATS = (*FILE_HEARTBEATS, "image")


def resolve_method(name: str, heart: Any = None) -> tuple[str, str]:
    """The method a run uses, and why, for a name that may be ``"auto"``.

    ``"auto"`` picks the cardiac-gated method (``"gated"``) when the run beats with the heart
    (``heart``, a :class:`mrc.cardiac.CardiacPhase` from R Wave Pointer, an ECG, a beating
    phantom or, without these, estimated from the images: :data:`GATED_HEARTBEATS`) and MRC
    otherwise (no heartbeat: breathing only); any other name is checked and used as it is.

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
    if heart is not None and heart.has_heartbeat and heart.source in GATED_HEARTBEATS:
        return "gated", (
            f"auto: gated (the run beats with the heart: {heart.note}; a roadmap library over "
            "the heart cycle, moved by the breathing between like phases)"
        )
    if heart is not None and heart.has_heartbeat:
        return "mrc", (
            f"auto: mrc ({heart.note}; a heartbeat of source {heart.source!r} is not one the "
            "gated library is used on: --method gated uses it anyway)"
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


# --------------------------------------------------------------------------- labels


@dataclass(frozen=True)
class Variant:
    """A method label: a registered method with a configuration (a row of the suite's tables).

    Attributes
    ----------
    label : str
        The name it is asked for by (``"mrc"``, ``"mrc-robust"``, ``"dense-nogof"``...).
    method : str
        Key of :data:`METHODS`.
    preset : str
        :class:`~mrc.config.MRCConfig` preset name.
    changes : tuple of (str, Any)
        Fields changed from the preset.
    description : str
    """

    label: str
    method: str
    preset: str = "paper"
    changes: tuple[tuple[str, Any], ...] = ()
    description: str = ""

    def config(self) -> MRCConfig:
        """The configuration this label runs with."""
        cfg = MRCConfig.preset(self.preset)
        return cfg.replace(**dict(self.changes)) if self.changes else cfg


#: Every label beyond the bare method names, by label (``mrc evaluate-suite``'s rows,
#: ``mrc evaluate-real``'s methods).
VARIANTS: dict[str, Variant] = {
    v.label: v
    for v in (
        Variant("mrc", "mrc", description="MRC as published (sparse flow, GOF; paper preset)"),
        Variant(
            "mrc-robust",
            "mrc",
            "robust",
            description="MRC + forward-backward check + locality weighting + warm-started "
            "and contrast-blind training tracks + live warm start + neighbour prior "
            "(the robust preset; ours, not in the paper)",
        ),
        Variant(
            "mrc-nogof",
            "mrc",
            changes=(("gof", False),),
            description="ablation: sparse flow without GOF",
        ),
        Variant("static", "static", description="static roadmap (no compensation)"),
        Variant("wssd", "wssd", description="WSSD (Zhu et al. 2010)"),
        Variant("crd", "crd", description="CRD (Wagner et al. 2021), needs the diaphragm"),
        Variant("gpr", "gpr", description="GPR in place of the linear model (supplement)"),
        Variant("dense", "dense", description="ablation: dense flow (DIS) with GOF"),
        Variant(
            "gated",
            "gated",
            "robust",
            description="cardiac-gated roadmap library on the robust preset's tracks, moved "
            "by dense flow from the library frame of the live phase (ours, not in the paper; "
            "the phase from the sequence's R waves, none without)",
        ),
        Variant(
            "dense-nogof",
            "dense",
            changes=(("gof", False),),
            description="ablation: dense flow (DIS) without GOF",
        ),
    )
}

#: Rows of the suite's main tables unless ``methods`` says otherwise.
DEFAULT_METHODS = ("mrc", "mrc-robust", "static", "wssd", "crd", "gpr", "dense")

#: Table VI: (paper's row name, variant label).
ABLATION = (
    ("sparse with GOF", "mrc"),
    ("sparse without GOF", "mrc-nogof"),
    ("dense with GOF", "dense"),
    ("dense without GOF", "dense-nogof"),
)

#: The label that stands for every registered method (:func:`parse_labels` with
#: ``expand_all``).
ALL_METHODS = "all"


def parse_labels(
    text: str | Sequence[str],
    *,
    known: Iterable[str] | None = None,
    name: str = "methods",
    expand_all: bool = False,
) -> tuple[str, ...]:
    """Method labels from ``"a,b"`` (or a sequence of such texts): in order, each once.

    The one validator of method names: the suite's rows, ``mrc evaluate-real``'s methods,
    ``mrc batch``'s methods all go through it, with one message.

    Parameters
    ----------
    text : str or sequence of str
        Comma-separated labels (blanks around them ignored).
    known : iterable of str, optional
        The labels accepted, in the order the message lists them; default every key of
        :data:`METHODS` and of :data:`VARIANTS` (sorted).
    name : str
        The parameter named in the message.
    expand_all : bool
        Accept :data:`ALL_METHODS` (``"all"``): every registered method, MRC first.

    Returns
    -------
    tuple of str

    Raises
    ------
    InputError
        No label, or a label not in `known`.

    Examples
    --------
    >>> parse_labels("mrc, static,mrc")
    ('mrc', 'static')
    >>> parse_labels("nope", known=METHODS, name="method")  # doctest: +ELLIPSIS
    Traceback (most recent call last):
    ...
    mrc.errors.InputError: method: unknown method 'nope'; expected some of mrc, gated, ...
    """
    choices = list(known) if known is not None else sorted(set(METHODS) | set(VARIANTS))
    allowed = set(choices)
    some = f"{ALL_METHODS!r} or some of" if expand_all else "some of"
    items = [text] if isinstance(text, str) else list(text)
    labels: list[str] = []
    for part in (p.strip() for item in items for p in str(item).split(",")):
        if not part:
            continue
        if expand_all and part == ALL_METHODS:
            labels += list(METHODS)
        elif part in allowed:
            labels.append(part)
        else:
            raise InputError(
                f"{name}: unknown method {part!r}; expected {some} {', '.join(choices)}",
                param=name,
            )
    if not labels:
        one = f"{ALL_METHODS!r} or one or more" if expand_all else "one or more"
        raise InputError(f"{name}: expected {one} of {', '.join(choices)}, got none", param=name)
    return tuple(dict.fromkeys(labels))

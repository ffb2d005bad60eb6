"""Baselines behind MRC's interface: static, WSSD, CRD, GPR and the dense-flow ablation.

Each class has ``method_name``, a classmethod ``fit(contrast_frames, reference, mask,
config=None, *, fov_mask=None, window=None)``, ``learning_time_s``, ``reference_mask`` and
``predict(frame) -> mrc.compensator.Prediction``. Importing this package registers them in
:data:`mrc.pipeline.METHODS` under ``static``, ``wssd``, ``crd``, ``gpr`` and ``dense``.

>>> from mrc.pipeline import METHODS
>>> import mrc.baselines
>>> sorted(METHODS)
['crd', 'dense', 'gpr', 'mrc', 'static', 'wssd']
"""

from __future__ import annotations

from mrc.baselines.crd import CRDCompensator
from mrc.baselines.dense import DenseFlowCompensator
from mrc.baselines.gpr import GPRCompensator
from mrc.baselines.static import StaticRoadmap
from mrc.baselines.wssd import WSSDCompensator
from mrc.pipeline import METHODS

__all__ = [
    "BASELINES",
    "CRDCompensator",
    "DenseFlowCompensator",
    "GPRCompensator",
    "StaticRoadmap",
    "WSSDCompensator",
]

#: Baseline classes by method name.
BASELINES = {
    cls.method_name: cls
    for cls in (StaticRoadmap, WSSDCompensator, CRDCompensator, GPRCompensator,
                DenseFlowCompensator)
}


def _registered(cls):
    def fit(contrast_frames, reference, mask, config, fov_mask, window):
        return cls.fit(contrast_frames, reference, mask, config, fov_mask=fov_mask,
                       window=window)

    fit.__name__ = f"_fit_{cls.method_name}"
    fit.__doc__ = f"Registry adapter of :meth:`{cls.__name__}.fit`."
    return fit


for _name, _cls in BASELINES.items():
    METHODS[_name] = _registered(_cls)

"""Baselines behind MRC's interface: static, WSSD, CRD, GPR and the dense-flow ablation.

Each class has ``method_name``, a classmethod ``fit(contrast_frames, reference, mask,
config=None, *, fov_mask=None, window=None)``, ``learning_time_s``, ``reference_mask`` and
``predict(frame) -> mrc.engine.compensator.Prediction`` (:class:`mrc.methods.Method`);
:data:`mrc.methods.METHODS` lists them with MRC.

>>> sorted(BASELINES)
['crd', 'dense', 'gpr', 'static', 'wssd']
"""

from __future__ import annotations

from mrc.baselines.crd import CRDCompensator
from mrc.baselines.dense import DenseFlowCompensator
from mrc.baselines.gpr import GPRCompensator
from mrc.baselines.static import StaticRoadmap
from mrc.baselines.wssd import WSSDCompensator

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


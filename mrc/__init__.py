"""MRC: Motion-Related Compensation of vascular roadmaps in X-ray fluoroscopy.

The engine of Yang et al., "Optical flow-based vascular respiratory motion compensation":
Shi-Tomasi corners split by the vessel mask, pyramidal Lucas-Kanade flows, a motion-related
model between vascular and non-vascular corners learnt on the contrasted frames, a Gaussian
outlier filter, and mapping of the reference vessel mask onto every live frame.

>>> import mrc
>>> mrc.MRCConfig.paper().rho_th
0.9
"""

from mrc.config import MRCConfig
from mrc.engine.compensator import (
    Compensator,
    IntensityWindow,
    Prediction,
    StageTimings,
    TrainingResult,
)
from mrc.errors import (
    InputError,
    ModelError,
    MRCError,
    NotEnoughCornersError,
    OutputError,
    PacsError,
    SequenceError,
    UnsupportedMethodError,
)

# The package version, the one place it is written (pyproject.toml reads it); reported by
# mrc --version, mrc-viewer --version and the DICOM exports' Software Versions.
__version__ = "0.2.0"

__all__ = [
    "Compensator",
    "InputError",
    "IntensityWindow",
    "MRCConfig",
    "MRCError",
    "ModelError",
    "NotEnoughCornersError",
    "OutputError",
    "PacsError",
    "Prediction",
    "SequenceError",
    "StageTimings",
    "TrainingResult",
    "UnsupportedMethodError",
    "__version__",
]

"""Deterministic X-ray fluoroscopy phantom of the liver with exact ground truth.

The oracle of every accuracy test: :func:`make_phantom` renders contrasted then live frames
of a breathing abdomen (soft-tissue texture, lung and diaphragm, ribs, static spine, table
edge and ruler, collimator, quantum noise) with a hepatic artery tree and a catheter, and
returns the true vessel mask and the true forward displacement of every frame. With
``heart_rate_bpm`` the tree and the tissue over it also beat (a coronary-like cardiac
deformation composed with the breathing; R-wave frames in the metadata). Given the
before-contrast frames of a real run (``background=``) it draws the same tree and motion on
that real X-ray background instead (real texture, ribs, collimator; noise and vessel
contrast measured on real runs). :func:`write_phantom` stores a phantom as a folder (whole or
not at all), :func:`load_truth` reads the truth back, :func:`measure_realism` measures noise,
vessel contrast and vesselness the same way on a phantom and on a real run.

Examples
--------
>>> from mrc.phantom import make_phantom
>>> ph = make_phantom(seed=0, n_frames=6, n_contrast=3)
>>> ph.reference in ph.contrast_frames
True
"""

from mrc.phantom._background import unshadowed_fov
from mrc.phantom._io import (
    Truth,
    check_phantom_folder,
    is_phantom_folder,
    load_truth,
    write_phantom,
)
from mrc.phantom._motion import invert_displacement
from mrc.phantom._phantom import Phantom, make_phantom
from mrc.phantom._realism import HALFWIDTH_BINS, Realism, measure_realism, noise_std

__all__ = ["HALFWIDTH_BINS", "Phantom", "Realism", "Truth", "check_phantom_folder",
           "invert_displacement", "is_phantom_folder", "load_truth", "make_phantom",
           "measure_realism", "noise_std", "unshadowed_fov", "write_phantom"]

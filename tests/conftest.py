"""Shared generators and fixtures of the test suite (never copied between test files)."""

from __future__ import annotations

import socket
from pathlib import Path

import cv2
import numpy as np
import pytest

SHARED_DATA = Path(__file__).resolve().parents[1].parent / "shared" / "data"


def textured_image(size: int = 256, *, seed: int = 0, sigma: float = 3.0) -> np.ndarray:
    """A smooth random texture with many Shi-Tomasi corners, (size, size) uint8."""
    rng = np.random.default_rng(seed)
    pad = 64
    noise = rng.normal(0.0, 1.0, (size + 2 * pad, size + 2 * pad)).astype(np.float32)
    tex = cv2.GaussianBlur(noise, (0, 0), sigma)
    tex = (tex - tex.mean()) / tex.std()
    return np.clip(128 + 40 * tex, 0, 255).astype(np.uint8)


def shifted(texture: np.ndarray, dx: float, dy: float, size: int) -> np.ndarray:
    """Crop of ``texture`` moved by ``(dx, dy)`` pixels: content at p goes to p + d."""
    pad = (texture.shape[0] - size) // 2
    m = np.float32([[1, 0, dx - pad], [0, 1, dy - pad]])
    return cv2.warpAffine(
        texture, m, (size, size), flags=cv2.INTER_LINEAR, borderMode=cv2.BORDER_REFLECT
    )


def line_mask(size: int, p0: tuple[int, int], p1: tuple[int, int], width: int = 5) -> np.ndarray:
    """A straight 'vessel' mask from p0 to p1 ((x, y) pixels), (size, size) bool."""
    m = np.zeros((size, size), np.uint8)
    cv2.line(m, p0, p1, 1, width)
    return m.astype(bool)


@pytest.fixture(scope="session", autouse=True)
def _throwaway_pseudonym_key(tmp_path_factory):
    """The whole session (and its subprocesses) uses a throw-away pseudonym key file.

    A de-identified export creates the site's key file when none exists; without this,
    a test would write the developer's own ``~/.config/mrc/pseudonym.key``.
    """
    with pytest.MonkeyPatch.context() as mp:
        mp.delenv("MRC_PSEUDONYM_KEY", raising=False)
        mp.setenv("MRC_PSEUDONYM_KEY_FILE",
                  str(tmp_path_factory.mktemp("site") / "pseudonym.key"))
        yield


@pytest.fixture(scope="session")
def texture256() -> np.ndarray:
    return textured_image(256, seed=1)


@pytest.fixture(scope="session")
def small_phantom():
    """A short synthetic phantom shared by the accuracy tests (seed 0)."""
    from mrc.phantom import make_phantom

    return make_phantom(seed=0, n_frames=40, n_contrast=14)


@pytest.fixture(scope="session")
def phantom_dir(tmp_path_factory, small_phantom) -> Path:
    """The small phantom written as a folder by ``write_phantom``."""
    from mrc.phantom import write_phantom

    out = tmp_path_factory.mktemp("phantom") / "seq0"
    write_phantom(small_phantom, out)
    return out


def require_shared_data(*parts: str) -> Path:
    """Path under ../shared/data, or skip the test when the data is absent."""
    path = SHARED_DATA.joinpath(*parts)
    if not path.exists():
        pytest.skip(f"shared test data not available: {path}")
    return path


#: The real 12-frame XA catheter run under ../shared/data (xa/SOURCE.md).
XA_CATHETER = ("xa", "XA-MONO2-8-12x-catheter.dcm")


@pytest.fixture(scope="module")
def orthanc_xa(tmp_path_factory):
    """A throw-away Orthanc with DICOMweb (``tests/_orthanc.py``) holding the XA catheter
    run, for the tests of a module; skipped with the reason where Orthanc cannot start."""
    from tests._orthanc import orthanc_missing, running_orthanc, upload

    reason = orthanc_missing()
    if reason:
        pytest.skip(reason)
    xa = require_shared_data(*XA_CATHETER)
    with running_orthanc(tmp_path_factory.mktemp("orthanc")) as server:
        upload(server, xa)
        yield server


@pytest.fixture()
def rerun_strict_mode():
    """Rerun's strict mode on for the test (a bad log call raises instead of warning)."""
    import rerun as rr

    before = rr.strict_mode()
    rr.set_strict_mode(True)
    yield
    rr.set_strict_mode(before)


def lk_error_against_truth(
    ph, t: int, allowed: np.ndarray, max_corners: int
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Pyramidal LK of Shi-Tomasi corners from a phantom's reference to frame ``t``.

    Returns
    -------
    tracked : ndarray, shape (N,), bool
        LK status of each corner.
    error : ndarray, shape (N,), float
        Distance of each tracked flow from the true displacement, pixels.
    true : ndarray, shape (N, 2), float
        The true displacement at each corner, pixels.
    """
    ref = ph.frames[ph.reference]
    corners = cv2.goodFeaturesToTrack(ref, max_corners, 0.01, 7, mask=allowed)
    assert corners is not None
    p0 = corners.reshape(-1, 2).astype(np.float32)
    p1, status, _ = cv2.calcOpticalFlowPyrLK(
        ref, ph.frames[t], p0, None, winSize=(21, 21), maxLevel=3,
        criteria=(cv2.TERM_CRITERIA_EPS | cv2.TERM_CRITERIA_COUNT, 30, 0.01))
    xi, yi = np.rint(p0[:, 0]).astype(int), np.rint(p0[:, 1]).astype(int)
    true = ph.true_displacement[t, yi, xi]
    return status.ravel() == 1, np.linalg.norm(p1 - p0 - true, axis=1), true


def live_frames(ph) -> list[int]:
    """A phantom's live frames: every frame not in its contrast phase, in order."""
    return [i for i in range(ph.frames.shape[0]) if i not in ph.contrast_frames]


def run_phantom(ph, config=None):
    """:func:`mrc.run.run_sequence` on a phantom: its reference, contrast phase, reference
    mask and field of view, with ``config`` (``None``: the default)."""
    from mrc.run import run_sequence

    return run_sequence(ph.frames, reference=ph.reference, contrast_frames=ph.contrast_frames,
                        mask=ph.reference_mask, config=config, fov_mask=ph.fov_mask)


def free_port() -> int:
    """A TCP port free on 127.0.0.1 now (for a throw-away server the tests start)."""
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])

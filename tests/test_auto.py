"""Automatic contrast phase, reference and vessel mask against the phantom's truth."""

import numpy as np
import pytest

from mrc import auto
from mrc.errors import InputError


def _dice(a, b):
    return 2 * (a & b).sum() / (a.sum() + b.sum())


@pytest.fixture(scope="module", params=[False, True], ids=["synthetic", "realistic"])
def phantom(request):
    from mrc.phantom import make_phantom

    return make_phantom(seed=1, realistic=request.param, n_frames=40)


def test_contrast_phase_matches_truth(phantom):
    phase = auto.detect_contrast_phase(phantom.frames)
    truth = set(phantom.contrast_frames)
    detected = set(phase.frames)
    assert detected <= truth  # no live frame is ever taken for a contrasted one
    accuracy = np.mean([(i in truth) == (i in detected) for i in range(phantom.frames.shape[0])])
    assert accuracy >= 0.8
    assert phase.energy.shape == (phantom.frames.shape[0],)
    assert phantom.contrast_level[phase.peak] > 0.8


def test_reference_is_well_contrasted(phantom):
    phase = auto.detect_contrast_phase(phantom.frames)
    ref = auto.pick_reference(phantom.frames, phase.frames, energy=phase.energy)
    assert ref in phase.frames
    assert phantom.contrast_level[ref] >= 0.8


def test_auto_mask_dice_against_true_mask(phantom):
    resp = auto.vessel_response(
        phantom.frames, phantom.reference, phantom.contrast_frames, fov_mask=phantom.fov_mask
    )
    assert resp.kind == "subtraction" and resp.matched_frame not in phantom.contrast_frames
    mask = auto.segment_vessels(resp)
    assert _dice(mask, phantom.reference_mask) >= 0.8
    looser = auto.segment_vessels(resp, threshold=resp.threshold * 0.5)
    assert looser.sum() > mask.sum()  # the threshold slider moves the cut


def test_vesselness_fallback_without_live_frames(phantom):
    cf = phantom.contrast_frames
    resp = auto.vessel_response(phantom.frames[list(cf)], phantom.reference, range(len(cf)))
    assert resp.kind == "vesselness" and resp.matched_frame is None
    assert auto.segment_vessels(resp).any()


def test_errors():
    flat = np.full((5, 64, 64), 100, np.uint8)
    with pytest.raises(InputError, match="no contrast phase found"):
        auto.detect_contrast_phase(flat)
    with pytest.raises(InputError, match="at least 3 frames"):
        auto.detect_contrast_phase(flat[:2])
    resp = auto.VesselResponse(np.zeros((64, 64), np.float32), "subtraction", 0.5, 1)
    with pytest.raises(InputError, match="no vessel left"):
        auto.segment_vessels(resp)

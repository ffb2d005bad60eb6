"""Automatic contrast phase, reference and vessel mask against the phantom's truth."""

import cv2
import numpy as np
import pytest
from scipy import ndimage as ndi

from mrc import auto
from mrc.errors import InputError
from tests.conftest import shifted, textured_image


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
    assert detected <= truth  # no live frame is ever taken for a contrasted one (seed 1)
    accuracy = np.mean([(i in truth) == (i in detected) for i in range(phantom.frames.shape[0])])
    assert accuracy >= 0.8
    assert phase.energy.shape == (phantom.frames.shape[0],)
    assert phantom.contrast_level[phase.peak] > 0.8


def test_reference_is_well_contrasted(phantom):
    phase = auto.detect_contrast_phase(phantom.frames)
    ref = auto.pick_reference(phantom.frames, phase.frames, energy=phase.energy)
    assert ref in phase.frames
    assert phantom.contrast_level[ref] >= 0.8


@pytest.mark.parametrize("seed", [0, 1, 6])
def test_reference_breathing_shift_is_measured_inside_the_field_of_view(seed):
    """Tissue moving inside a round field of view, a strong static pattern outside it (a
    collimator, a grid): only inside the field of view does the most cranial frame show."""
    size, dys = 256, [0.0, 3.0, -4.0, 2.0, -1.0, 5.0]  # frame 2 is the most cranial
    yy, xx = np.mgrid[:size, :size]
    fov = (yy - size / 2) ** 2 + (xx - size / 2) ** 2 < (0.35 * size) ** 2
    rng = np.random.default_rng(seed)
    tissue = textured_image(size + 64, seed=seed, sigma=3.0)
    static = (textured_image(size - 128, seed=100 + seed, sigma=2.0).astype(np.float32) - 128)
    frames = np.stack([
        np.where(fov, 0.3 * shifted(tissue, 0.0, dy, size).astype(np.float32), 3 * static + 128)
        for dy in dys]).astype(np.float32)
    frames += rng.normal(0, 2, frames.shape).astype(np.float32)
    energy = np.ones(len(dys))  # every frame as well filled
    assert auto.pick_reference(frames, range(6), energy=energy, fov_mask=fov) == 2
    with pytest.raises(ValueError, match="fov_mask"):
        auto.pick_reference(frames, range(6), energy=energy, fov_mask=fov[:10])


def test_auto_mask_dice_against_true_mask(phantom):
    resp = auto.vessel_response(
        phantom.frames, phantom.reference, phantom.contrast_frames, fov_mask=phantom.fov_mask
    )
    assert resp.kind == "subtraction" and resp.matched_frame not in phantom.contrast_frames
    mask = auto.segment_vessels(resp)
    # The mask keeps the catheter on purpose (it enters the vessels it injects); the
    # phantom's truth holds the vessels alone, so the catheter is left out of this score.
    scored = ~ndi.binary_dilation(phantom.catheter_mask & ~phantom.reference_mask, iterations=3)
    assert _dice(mask & scored, phantom.reference_mask & scored) >= 0.85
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


# ------------------------------------------------------------------ real angiograms

RCA = ("xa-rca-fodicom", "HasFragmentSequence.dcm")
# Points on the contrasted right coronary artery of frame 70 ((x, y) pixels, checked by
# eye on the frame: dark lumen) and on background tissue away from any vessel.
RCA_VESSEL_POINTS = [(125, 260), (177, 150), (116, 300), (146, 200), (190, 372), (215, 125)]
RCA_BACKGROUND_POINTS = [(400, 250), (60, 100), (300, 200), (250, 450), (30, 300)]


@pytest.fixture(scope="module")
def rca():
    from mrc.fov import detect_field_of_view
    from mrc.io import load_sequence
    from tests.conftest import require_shared_data

    seq = load_sequence(require_shared_data(*RCA))
    fov = detect_field_of_view(seq.frames)
    return seq.frames, fov, auto.detect_contrast_phase(seq.frames, fov_mask=fov)


def test_real_rca_contrast_phase_starts_at_the_onset(rca):
    frames, _, phase = rca
    # The dye leaves the catheter at frame 15 and fills the artery from 16-17 (by eye);
    # the phase must start within 3 frames of that and never before it.
    assert phase.kind == "rise"
    assert 15 <= phase.onset <= 18
    assert phase.frames[-1] == frames.shape[0] - 1  # contrast stays to the end of the run
    assert phase.energy.shape == (frames.shape[0],)
    assert phase.energy[:15].max() < phase.threshold < phase.energy[phase.peak]


@pytest.mark.parametrize(
    ("start", "stop", "reverse"),
    [(8, 96, False), (12, 96, False), (0, 40, False), (0, 24, False), (0, 96, True)],
    ids=["89pct", "93pct", "55pct", "25pct", "reversed"],
)
def test_real_rca_phase_for_any_share_and_order(rca, start, stop, reverse):
    frames, fov, _ = rca
    idx = np.arange(start, stop)[:: -1 if reverse else 1]
    phase = auto.detect_contrast_phase(frames[idx], fov_mask=fov)
    detected = idx[list(phase.frames)]
    assert phase.kind == "rise"
    assert 15 <= detected.min() <= 18 + 1  # the onset, whatever comes before or after
    assert detected.max() == stop - 1


def test_real_rca_reference_and_mask(rca):
    frames, fov, phase = rca
    ref = auto.pick_reference(frames, phase.frames, energy=phase.energy)
    score = phase.energy
    assert ref in phase.frames
    assert score[ref] >= 0.8 * score.max()  # the well-filled part, never the wash-in
    resp = auto.vessel_response(frames, 70, phase.frames, fov_mask=fov)
    assert resp.kind == "subtraction" and resp.matched_frame < phase.onset
    mask = auto.segment_vessels(resp)
    assert 0.02 <= mask.mean() <= 0.10
    assert auto.mask_area_note(mask, fov) is None
    for x, y in RCA_VESSEL_POINTS:
        assert mask[y, x], f"vessel point {(x, y)} is outside the mask"
    for x, y in RCA_BACKGROUND_POINTS:
        assert not mask[y - 3 : y + 4, x - 3 : x + 4].any(), f"background {(x, y)} in mask"
    # no part of the mask on the collimator border
    assert not (mask & ~ndi.binary_erosion(fov, iterations=6)).any()


def test_real_xa_without_injection_is_uniform():
    from mrc.io import load_sequence
    from tests.conftest import require_shared_data

    frames = load_sequence(require_shared_data("xa", "XA-MONO2-8-12x-catheter.dcm")).frames
    phase = auto.detect_contrast_phase(frames)
    assert phase.kind == "uniform"
    assert phase.frames == tuple(range(frames.shape[0]))
    assert "no contrast injection" in phase.note and "transient" in phase.note


def test_mask_area_note():
    mask = np.zeros((100, 100), bool)
    mask[:5, :10] = True
    assert "only 0.5%" in auto.mask_area_note(mask)
    mask[:50] = True
    assert "likely holds background" in auto.mask_area_note(mask)
    mask[:] = False
    mask[:10, :50] = True
    assert auto.mask_area_note(mask) is None


@pytest.mark.parametrize(
    ("call", "match"),
    [
        (lambda: auto.vesselness(np.zeros((2, 8, 8))), r"frame: expected shape \(H, W\)"),
        (lambda: auto.contrast_score(np.zeros((8, 8))), r"frames: expected shape \(T, H, W\)"),
        (
            lambda: auto.detect_contrast_phase(np.zeros((8, 8))),
            r"frames: expected shape \(T, H, W\)",
        ),
        (
            lambda: auto.vessel_response(np.zeros((8, 8)), 0, [0]),
            r"frames: expected shape \(T, H, W\)",
        ),
        (lambda: auto.segment_vessels(np.zeros(8)), r"response: expected shape \(H, W\)"),
    ],
)
def test_shape_errors_name_the_parameter(call, match):
    with pytest.raises(InputError, match=match):
        call()


# --- the whole tree: vessels seen over the filled phase ---------------------------------------


def _tube_frames(draw, seed: int) -> np.ndarray:
    """12 frames (256x256) of a static textured background, light noise, and the tubes
    ``draw(frame, t, dark)`` draws in frame ``t`` (uint8, (12, 256, 256))."""
    rng = np.random.default_rng(seed)
    bg = cv2.GaussianBlur(textured_image(256, seed=3, sigma=8.0), (0, 0), 2).astype(np.float32)
    frames = []
    for t in range(12):
        f = bg.copy()
        draw(f, t, float(f.mean() - 60))
        f += rng.normal(0, 2, f.shape)
        frames.append(np.clip(f, 0, 255).astype(np.uint8))
    return np.stack(frames)


@pytest.fixture(scope="module")
def late_branch():
    """12 frames: 0-3 without contrast, a trunk from frame 4, a branch off it from frame 8
    only, and a stray tube in frame 6 only (static anatomy, light noise)."""

    def draw(f, t, dark):
        if t >= 4:
            cv2.line(f, (40, 128), (220, 128), dark, 5)
        if t >= 8:
            cv2.line(f, (130, 128), (130, 230), dark, 4)
        if t == 6:
            cv2.line(f, (30, 30), (90, 40), dark, 4)

    frames = _tube_frames(draw, seed=0)
    branch = np.zeros(frames.shape[1:], np.uint8)
    cv2.line(branch, (130, 140), (130, 225), 1, 3)
    return frames, tuple(range(4, 12)), branch.astype(bool)


def test_fused_mask_holds_the_branch_that_fills_late(late_branch):
    frames, contrast, branch = late_branch
    ref = auto.segment_vessels(auto.vessel_response(frames, 5, contrast), min_size=16)
    fused = auto.fuse_filled_phase(frames, 5, contrast, ref, n_frames=8, min_votes=2)
    assert fused.mask[ref].all()  # nothing of the reference is lost
    assert ref[branch].mean() < 0.2  # the reference does not see the branch ...
    assert fused.mask[branch].mean() > 0.45  # ... the fused mask holds most of it
    assert not fused.mask[25:45, 30:90].any()  # a tube seen in one frame only is not added
    assert len(fused.frames) == 7 and "added to the reference's" in fused.note
    with pytest.raises(InputError, match="n_frames and min_votes"):
        auto.fuse_filled_phase(frames, 5, contrast, ref, n_frames=0)


def test_fused_mask_adds_branches_not_the_trees_edge_seen_off():
    """The trunk seen 2 px off in the later frames (a heartbeat the coarse flow does not
    undo) is the tree's own edge: not added; the branch that fills late is."""

    def draw(f, t, dark):
        if t >= 4:
            cv2.line(f, (40, 128 if t < 8 else 130), (220, 128 if t < 8 else 130), dark, 5)
        if t >= 8:
            cv2.line(f, (130, 130), (130, 230), dark, 4)

    frames = _tube_frames(draw, seed=1)
    contrast = tuple(range(4, 12))
    ref = auto.segment_vessels(auto.vessel_response(frames, 5, contrast), min_size=16)
    fused = auto.fuse_filled_phase(frames, 5, contrast, ref, n_frames=8, min_votes=2)
    branch = np.zeros(ref.shape, np.uint8)
    cv2.line(branch, (130, 142), (130, 225), 1, 3)
    assert fused.mask[branch.astype(bool)].mean() > 0.45
    assert not fused.added[:, 40:110].any() and not fused.added[:, 150:220].any()

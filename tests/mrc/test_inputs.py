"""The input policy shared by both CLIs and the app (mrc/inputs.py)."""

from pathlib import Path

import numpy as np
import pytest

from mrc.config import MRCConfig
from mrc.errors import InputError
from mrc.inputs import (
    MASK_FUSION_FRAMES,
    build_config,
    resolve_contrast_frames,
    resolve_field_of_view,
    resolve_reference,
    resolve_run_inputs,
    save_mask,
    segment_frame,
    truth_beside,
)
from mrc.io import load_mask, load_sequence


def test_phantom_folder_supplies_everything(phantom_dir, small_phantom):
    seq = load_sequence(phantom_dir)
    got = resolve_run_inputs(seq)
    assert got.reference == small_phantom.reference
    assert got.contrast_frames == tuple(small_phantom.contrast_frames)
    np.testing.assert_array_equal(got.mask, small_phantom.reference_mask)
    assert not got.mask_is_auto and got.contrast_score is None
    assert not any("automatically" in n for n in got.notes)


def test_plain_values_win_and_auto_is_noted(phantom_dir, small_phantom):
    seq = load_sequence(phantom_dir)
    mask = small_phantom.reference_mask.copy()
    mask[:, :256] = False
    got = resolve_run_inputs(seq, reference="3", contrast_frames=[5, 0, 1, 2, 3, 4], mask=mask,
                             fov="none")
    assert got.reference == 3 and got.contrast_frames == (0, 1, 2, 3, 4, 5)
    np.testing.assert_array_equal(got.mask, mask)
    assert got.fov_mask is None
    auto = resolve_run_inputs(seq, contrast_frames="auto", reference="auto")
    assert auto.contrast_score.shape == (seq.n_frames,)
    assert auto.contrast_threshold is not None and auto.reference in auto.contrast_frames
    assert any(n.startswith("contrast frames") and "automatically" in n for n in auto.notes)


@pytest.mark.parametrize(
    ("kwargs", "match"),
    [
        ({"reference": "x"}, r"^reference: expected a frame index or 'auto'"),
        ({"contrast_frames": "9-3"}, r"^contrast_frames: range '9-3' ends before it starts"),
        ({"contrast_frames": "0-999"}, r"^contrast_frames: frame 40 is out of range"),
        ({"mask": np.zeros((512, 512), bool)}, r"^mask: the vessel mask is empty"),
        ({"fov": np.ones((3, 3), bool)}, r"^fov: expected a bool array of shape \(512, 512\)"),
    ],
)
def test_errors_name_the_parameter_not_a_flag(phantom_dir, kwargs, match):
    with pytest.raises(InputError, match=match):
        resolve_run_inputs(load_sequence(phantom_dir), **kwargs)


def test_build_config_and_truth_and_mask_round_trip(tmp_path, phantom_dir, small_phantom):
    assert build_config() == MRCConfig.default() == MRCConfig.robust()
    assert build_config("paper") == MRCConfig.paper()
    cfg = build_config("robust", rho_th=0.8, fallback=False, nonvascular_corners=50)
    assert (cfg.rho_th, cfg.fallback, cfg.max_nonvascular_corners) == (0.8, False, 50)
    assert cfg.fb_max_error == MRCConfig.robust().fb_max_error
    assert truth_beside(phantom_dir).masks.shape == small_phantom.true_masks.shape
    assert truth_beside(tmp_path) is None
    path = save_mask(tmp_path / "m.png", small_phantom.reference_mask)
    np.testing.assert_array_equal(load_mask(path, (512, 512)), small_phantom.reference_mask)


def test_input_paths_lists_what_a_run_reads(tmp_path):
    from mrc.inputs import input_paths

    assert input_paths(tmp_path / "cine.dcm") == [str(tmp_path / "cine.dcm")]
    assert input_paths("c.npy", mask="m.png", fov="none") == ["c.npy", "m.png"]
    assert input_paths("c.npy", mask="auto", fov=Path("f.png")) == ["c.npy", "f.png"]
    assert input_paths("c.npy", mask=np.ones((2, 2), bool)) == ["c.npy"]


def test_score_contrast_and_what_the_app_needs(phantom_dir, small_phantom):
    seq = load_sequence(phantom_dir)
    got = resolve_run_inputs(seq, score_contrast=True)
    assert got.contrast_frames == tuple(small_phantom.contrast_frames)  # the folder's own
    assert got.phase is not None and got.contrast_score is got.phase.energy
    assert got.contrast_threshold == got.phase.threshold
    assert [n for n in got.notes if n.startswith("contrast frames")] == [
        f"contrast frames 0-13 from the phantom folder (detected automatically: "
        f"{got.phase.frames[0]}-{got.phase.frames[-1]}, {got.phase.note})"]
    assert got.response is None and got.mask_min_size is None  # the folder's own mask
    plain = resolve_run_inputs(seq, mask="auto", reference="auto")
    assert plain.phase is None and plain.response.image.shape == (512, 512)
    assert plain.mask_min_size == 100 and plain.mask.any()


def test_the_steps_make_the_policy(phantom_dir, small_phantom):
    """resolve_run_inputs is its steps (which mrc evaluate-real takes one by one)."""
    seq = load_sequence(phantom_dir)
    got = resolve_run_inputs(seq, contrast_frames="auto", reference="auto", mask="auto",
                             fov="auto")
    fov, fov_note = resolve_field_of_view(seq.frames, "auto")
    contrast, phase, contrast_note = resolve_contrast_frames(seq.frames, "auto", fov_mask=fov)
    ref, ref_note = resolve_reference(seq.frames, "auto", contrast, energy=phase.energy,
                                      fov_mask=fov)
    mask, response, min_size = segment_frame(seq.frames, ref, contrast, fov_mask=fov)
    from mrc.auto import fuse_filled_phase

    fused = fuse_filled_phase(seq.frames, ref, contrast, mask, fov_mask=fov,
                              n_frames=MASK_FUSION_FRAMES)
    assert (got.contrast_frames, got.reference, got.mask_min_size) == (contrast, ref, min_size)
    assert (got.fov_mask is None) == (fov is None)
    np.testing.assert_array_equal(got.mask, fused.mask)
    np.testing.assert_array_equal(got.response.image, response.image)
    assert got.notes[: 3 - (not fov_note)] == tuple(n for n in (fov_note, contrast_note,
                                                                ref_note) if n)
    assert ref_note == f"reference frame {ref} picked automatically"
    # The sequence's own values when nothing is given; "none": no field of view.
    own = small_phantom.reference_mask
    given, note = resolve_field_of_view(seq.frames, None, own=own)
    assert given is own and note == ""
    assert resolve_field_of_view(seq.frames, "none", own=own) == (None, "")
    assert resolve_reference(seq.frames, None, contrast, own=4) == (4, "")
    assert resolve_contrast_frames(seq.frames, None, own=[1, 2, 3]) == ((1, 2, 3), None, "")


def test_an_automatic_mask_is_fused_over_the_filled_phase(tmp_path):
    """A tree that fills from the catheter tip outward: the reference's own segmentation
    misses the late branches, the default fused mask holds more of the true tree, and
    ``mask_fusion=0`` is the reference's segmentation alone. A given mask is never fused."""
    from mrc.metrics import centerline
    from mrc.phantom import make_phantom, write_phantom

    ph = make_phantom(seed=1, n_frames=20, n_contrast=14, filling_frames=12)
    write_phantom(ph, tmp_path / "filling")
    seq = load_sequence(tmp_path / "filling")
    fused = resolve_run_inputs(seq, mask="auto")
    alone = resolve_run_inputs(seq, mask="auto", mask_fusion=0)
    assert alone.mask_fused is None
    assert not any("fused" in n for n in alone.notes)
    assert fused.mask_fused is not None and fused.mask_fused.added.any()
    assert fused.notes[-1].startswith(f"vessel mask fused over {MASK_FUSION_FRAMES} filled")
    assert not (alone.mask & ~fused.mask).any()          # it keeps the reference's own
    tree = centerline(ph.reference_mask)
    assert fused.mask[tree].mean() > alone.mask[tree].mean() + 0.1
    given = resolve_run_inputs(seq)                        # the folder's own mask
    assert given.mask_fused is None
    np.testing.assert_array_equal(given.mask, ph.reference_mask)


def test_a_run_without_a_contrast_free_frame_is_not_fused():
    """The real catheter run has no frame without contrast: its mask is the vesselness
    alone (every dark tube), so nothing is fused into it, and the notes say why."""
    from tests.conftest import XA_CATHETER, require_shared_data

    seq = load_sequence(require_shared_data(*XA_CATHETER))
    got = resolve_run_inputs(seq, mask="auto")
    assert got.response.kind == "vesselness" and got.mask_fused is None
    assert any(n.startswith("vessel mask not fused over the other contrasted frames")
               for n in got.notes)
    alone = resolve_run_inputs(seq, mask="auto", mask_fusion=0)
    np.testing.assert_array_equal(got.mask, alone.mask)

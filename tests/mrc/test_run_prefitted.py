"""RunLoop with methods fitted beforehand (the app learns while the user checks the mask)."""

import numpy as np
import pytest

from mrc import MRCConfig
from mrc.errors import InputError
from mrc.run import RunLoop, fit_method


def _loop(ph, **kw):
    return RunLoop(ph.frames, reference=ph.reference, contrast_frames=ph.contrast_frames,
                   mask=ph.reference_mask, methods=["mrc", "static"],
                   config=MRCConfig.robust(), **kw)


def test_a_prefitted_method_is_not_fitted_again_and_predicts_the_same(small_phantom):
    ph = small_phantom
    fresh = _loop(ph)
    list(fresh.fit())
    list(fresh.predict())
    comp = fit_method("mrc", ph.frames, reference=ph.reference,
                      contrast_frames=ph.contrast_frames, mask=ph.reference_mask,
                      config=MRCConfig.robust())
    # Used once already, as an earlier run would: its warm live tracks must not carry over.
    for i in range(ph.frames.shape[0] - 1, ph.frames.shape[0] // 2, -1):
        comp.predict(ph.frames[i])
    reused = _loop(ph, fitted={"mrc": comp})
    fitted = dict(reused.fit())
    assert fitted["mrc"] is comp
    assert fitted["static"] is not None
    list(reused.predict())
    a, b = fresh.result("mrc"), reused.result("mrc")
    np.testing.assert_array_equal(a.masks, b.masks)
    np.testing.assert_array_equal(a.lost, b.lost)
    np.testing.assert_allclose(a.expected_error_px, b.expected_error_px, equal_nan=True)


def test_a_prefitted_method_outside_the_run_is_refused(small_phantom):
    comp = fit_method("static", small_phantom.frames, reference=small_phantom.reference,
                      contrast_frames=small_phantom.contrast_frames,
                      mask=small_phantom.reference_mask)
    with pytest.raises(InputError, match="fitted: methods \\['gated'\\]"):
        RunLoop(small_phantom.frames, reference=small_phantom.reference,
                contrast_frames=small_phantom.contrast_frames, mask=small_phantom.reference_mask,
                methods=["mrc"], fitted={"gated": comp})

import numpy as np
import pytest
from conftest import shifted, textured_image

from mrc.config import MRCConfig
from mrc.engine.tracking import ReferenceTracker
from mrc.errors import InputError

SIZE = 256


@pytest.fixture(scope="module")
def tex():
    return textured_image(SIZE, seed=2)


def _grid():
    g = np.linspace(40, SIZE - 40, 8)
    return np.array([(x, y) for x in g for y in g], np.float32)


def test_zero_motion_gives_zero_flow(tex):
    ref = shifted(tex, 0, 0, SIZE)
    res = ReferenceTracker(ref).track(ref, _grid())
    assert res.tracked.all()
    np.testing.assert_allclose(res.flow, 0.0, atol=1e-3)


@pytest.mark.parametrize("config", [MRCConfig.paper(), MRCConfig.robust()], ids=["paper", "robust"])
def test_translation_recovered_to_a_tenth_of_a_pixel(tex, config):
    ref = shifted(tex, 0, 0, SIZE)
    frame = shifted(tex, 3.4, -1.7, SIZE)  # asymmetric x/y pins the axis order
    res = ReferenceTracker(ref, config).track(frame, _grid())
    assert res.tracked.mean() > 0.95
    med = np.median(res.flow[res.tracked], axis=0)
    np.testing.assert_allclose(med, [3.4, -1.7], atol=0.1)
    np.testing.assert_allclose(res.points, _grid() + res.flow, atol=1e-5)


def test_forward_backward_check_drops_points_on_a_changed_region(tex):
    ref = shifted(tex, 0, 0, SIZE)
    frame = shifted(tex, 2.0, 0.0, SIZE)
    frame[:, : SIZE // 2] = shifted(textured_image(SIZE, seed=99), 0, 0, SIZE)[
        :, : SIZE // 2
    ]  # unrelated content
    pts = _grid()
    res = ReferenceTracker(ref, MRCConfig.robust()).track(frame, pts)
    left = pts[:, 0] < SIZE // 2 - 30
    right = pts[:, 0] > SIZE // 2 + 30  # windows (21 px) clear of the changed half
    assert res.fb_error is not None
    assert res.tracked[right].mean() > 0.9
    assert res.tracked[left].mean() < 0.5


def test_bad_frames_are_clear_errors(tex):
    ref = shifted(tex, 0, 0, SIZE)
    tr = ReferenceTracker(ref)
    with pytest.raises(InputError, match="expected shape"):
        tr.track(ref[:100], _grid())
    with pytest.raises(InputError, match="uint8"):
        tr.track(ref.astype(np.float32), _grid())
    assert tr.track(ref, np.empty((0, 2), np.float32)).flow.shape == (0, 2)
    with pytest.raises(InputError, match=r"points: expected shape \(N, 2\), got shape \(4, 3\)"):
        tr.track(ref, np.zeros((4, 3), np.float32))


def test_warm_start_gives_the_same_track_with_fewer_levels(tex):
    ref = shifted(tex, 0, 0, SIZE)
    near = shifted(tex, 5.5, -4.0, SIZE)
    far = shifted(tex, 6.0, -4.5, SIZE)
    tr = ReferenceTracker(ref)
    cold = tr.track(far, _grid())
    warm = tr.track(far, _grid(), initial=tr.track(near, _grid()).points, max_level=1)
    ok = cold.tracked & warm.tracked
    assert ok.mean() > 0.95
    np.testing.assert_allclose(warm.points[ok], cold.points[ok], atol=0.05)


@pytest.mark.parametrize("warm", [False, True], ids=["cold", "warm"])
def test_track_contrasted_follows_every_frame_from_the_reference(tex, warm):
    from mrc.engine.tracking import track_contrasted

    shifts = [(-2.0, 1.0), (-1.0, 0.5), (0.0, 0.0), (1.5, -1.0), (3.0, -2.0), (4.5, -3.0)]
    frames = np.stack([shifted(tex, dx, dy, SIZE) for dx, dy in shifts])
    config = MRCConfig.paper().replace(lk_warm_start=warm)
    tracker = ReferenceTracker(frames[2], config)
    assert tracker.warm_max_level == (config.lk_warm_max_level if warm else None)
    flows, tracked = track_contrasted(tracker, frames, 2, _grid())
    assert flows.shape == (6, len(_grid()), 2) and tracked.shape == (6, len(_grid()))
    assert tracked[2].all() and not flows[2].any()  # the reference: zero by definition
    for m, shift in enumerate(shifts):
        assert tracked[m].mean() > 0.95
        np.testing.assert_allclose(np.median(flows[m][tracked[m]], axis=0), shift, atol=0.1)

import numpy as np
import pytest

from mrc.config import MRCConfig
from mrc.engine.tracking import ReferenceTracker
from mrc.errors import InputError
from tests.conftest import shifted, textured_image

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


class _CallLog:
    """A ReferenceTracker that records how each ``track`` call was made."""

    def __init__(self, tracker):
        self._tracker = tracker
        self.warm_max_level = tracker.warm_max_level
        self.live_warm_max_level = tracker.live_warm_max_level
        self.live_warm_min_tracked = tracker.live_warm_min_tracked
        self.warm_retry = tracker.warm_retry
        self.warm_from_reference = tracker.warm_from_reference
        self.calls = []
        self.backward_from_step = []

    def track(self, frame, points, *, initial=None, max_level=None, backward_from_step=False):
        self.calls.append((len(points), initial is not None, max_level))
        self.backward_from_step.append(backward_from_step)
        return self._tracker.track(
            frame,
            points,
            initial=initial,
            max_level=max_level,
            backward_from_step=backward_from_step,
        )


@pytest.mark.parametrize("fb", [None, 1.0], ids=["paper", "fb"])
def test_track_live_warm_starts_from_the_previous_frame(tex, fb):
    from mrc.engine.tracking import track_live

    config = MRCConfig.paper().replace(lk_live_warm_start=True, fb_max_error=fb)
    ref = shifted(tex, 0.0, 0.0, SIZE)
    log = _CallLog(ReferenceTracker(ref, config))
    assert log.live_warm_max_level == config.lk_live_warm_max_level
    first = track_live(log, shifted(tex, 3.0, -2.0, SIZE), _grid())  # no previous: cold
    assert log.calls == [(len(_grid()), False, None)]
    frame = shifted(tex, 3.5, -2.5, SIZE)
    warm = track_live(log, frame, _grid(), first)
    assert log.calls[1] == (len(_grid()), True, config.lk_live_warm_max_level)
    assert log.backward_from_step[1]  # the backward pass does not start at its answer
    cold = ReferenceTracker(ref, config).track(frame, _grid())
    ok = warm.tracked & cold.tracked
    assert ok.mean() > 0.95
    np.testing.assert_allclose(warm.points[ok], cold.points[ok], atol=0.05)
    # Still measured from the reference: the flow is the whole shift, not the step.
    np.testing.assert_allclose(np.median(warm.flow[ok], axis=0), (3.5, -2.5), atol=0.1)


def test_track_live_retries_failed_points_with_the_full_pyramid(tex):
    from mrc.engine.tracking import TrackResult, track_live

    config = MRCConfig.paper().replace(lk_live_warm_start=True, lk_live_warm_max_level=0)
    log = _CallLog(ReferenceTracker(shifted(tex, 0.0, 0.0, SIZE), config))
    frame = shifted(tex, 6.0, 4.0, SIZE)
    pts = _grid()
    good = log._tracker.track(frame, pts)
    # A previous frame whose tracks of the first 10 points lay outside the image (a
    # one-level pass from there fails) and which lost 5 others: those 15 are tracked from
    # scratch, the 5 lost ones without a warm try.
    wrong = good.points.copy()
    wrong[:10] = -40.0
    was_tracked = good.tracked.copy()
    was_tracked[10:15] = False
    previous = TrackResult(wrong, wrong - pts, was_tracked)
    res = track_live(log, frame, pts, previous)
    assert log.calls[0] == (len(pts) - 5, True, 0)
    assert len(log.calls) == 2 and log.calls[1][1:] == (False, None)
    assert 15 <= log.calls[1][0] < len(pts) // 2
    assert res.tracked.mean() > 0.95
    np.testing.assert_allclose(np.median(res.flow[res.tracked], axis=0), (6.0, 4.0), atol=0.1)


@pytest.mark.parametrize("from_reference", [False, True], ids=["cold-next", "warm-next"])
def test_track_contrasted_next_to_the_reference_starts_warm_with_the_option(tex, from_reference):
    from mrc.engine.tracking import track_contrasted

    shifts = [(-2.0, 1.0), (-1.0, 0.5), (0.0, 0.0), (1.5, -1.0), (3.0, -2.0), (4.5, -3.0)]
    frames = np.stack([shifted(tex, dx, dy, SIZE) for dx, dy in shifts])
    config = MRCConfig.paper().replace(
        lk_warm_start=True, lk_warm_max_level=1, lk_warm_from_reference=from_reference
    )
    log = _CallLog(ReferenceTracker(frames[2], config))
    flows, tracked = track_contrasted(log, frames, 2, _grid())
    n = len(_grid())
    cold_full = [c for c in log.calls if c == (n, False, None)]
    # Without the option the two neighbours of the reference (frames 3 and 1) start cold.
    assert len(cold_full) == (0 if from_reference else 2)
    assert log.calls[0] == ((n, True, 1) if from_reference else (n, False, None))
    for m, shift in enumerate(shifts):
        assert tracked[m].mean() > 0.95
        np.testing.assert_allclose(np.median(flows[m][tracked[m]], axis=0), shift, atol=0.1)


def test_warm_retry_tracks_the_failed_warm_tracks_again_from_scratch(tex):
    from mrc.engine.tracking import track_contrasted

    # A jump of 20 px between the reference's neighbour and the next frame: a warm pass on
    # the base image only, from the neighbour's tracks, fails for many points.
    shifts = [(0.0, 0.0), (0.5, 0.0), (16.5, 12.0)]
    frames = np.stack([shifted(tex, dx, dy, SIZE) for dx, dy in shifts])
    n = len(_grid())
    runs = {}
    for retry in (False, True):
        config = MRCConfig.paper().replace(
            lk_warm_start=True, lk_warm_max_level=0, lk_warm_retry=retry, fb_max_error=1.0
        )
        log = _CallLog(ReferenceTracker(frames[0], config))
        runs[retry] = (log.calls, *track_contrasted(log, frames, 0, _grid()))
    calls, flows, tracked = runs[False]
    failed = int((~tracked[2]).sum())
    assert calls == [(n, False, None), (n, True, 0)] and failed > 5  # no retry
    calls, flows, tracked = runs[True]
    assert calls == [(n, False, None), (n, True, 0), (failed, False, None)]
    assert tracked[2].mean() > 0.95
    np.testing.assert_allclose(np.median(flows[2][tracked[2]], axis=0), (16.5, 12.0), atol=0.1)


def test_track_live_is_cold_without_the_option(tex):
    from mrc.engine.tracking import track_live

    tracker = ReferenceTracker(shifted(tex, 0.0, 0.0, SIZE), MRCConfig.paper())
    assert tracker.live_warm_max_level is None
    log = _CallLog(tracker)
    frame = shifted(tex, 2.0, 1.0, SIZE)
    first = track_live(log, frame, _grid())
    again = track_live(log, frame, _grid(), first)
    assert [c[1:] for c in log.calls] == [(False, None), (False, None)]
    assert np.array_equal(first.points, again.points)


def test_track_live_starts_over_after_a_sudden_jump(tex):
    """Fewer than lk_live_warm_min_tracked warm tracks pass: the whole frame goes cold."""
    from mrc.engine.tracking import track_live

    config = MRCConfig.robust()
    log = _CallLog(ReferenceTracker(shifted(tex, 0.0, 0.0, SIZE), config))
    pts = _grid()
    first = track_live(log, shifted(tex, 1.0, 1.0, SIZE), pts)
    assert first.tracked.mean() > 0.9
    log.calls.clear()
    # The image jumps by 25 px: a one-level pass from the last frame's tracks fails.
    jumped = shifted(tex, 26.0, 1.0, SIZE)
    res = track_live(log, jumped, pts, first)
    assert log.calls[0][1:] == (True, 0)
    assert log.calls[1] == (len(pts), False, None)  # every point, from scratch
    assert len(log.calls) == 2
    cold = ReferenceTracker(shifted(tex, 0.0, 0.0, SIZE), config).track(jumped, pts)
    np.testing.assert_array_equal(res.tracked, cold.tracked)
    np.testing.assert_allclose(res.points[res.tracked], cold.points[cold.tracked], atol=1e-4)
    # Without the guard the frame keeps its warm tracks and retries only the failures.
    log2 = _CallLog(
        ReferenceTracker(
            shifted(tex, 0.0, 0.0, SIZE), config.replace(lk_live_warm_min_tracked=0.0)
        )
    )
    track_live(log2, jumped, pts, first)
    assert log2.calls[1][0] < len(pts) or len(log2.calls) == 1


# --------------------------------------------------------------------------- reused probe tracks


@pytest.mark.parametrize("threshold", [1.0, 0.05], ids=["preset", "tight"])
def test_probe_first_pass_is_the_trackers_own_first_call(tex, threshold):
    """The probe's neighbour tracks, narrowed to the tracker's threshold, equal bit for bit
    what the tracker's first call on those frames gives (so learning need not make it)."""
    from mrc.engine.fb_threshold import probe_fb_threshold

    shifts = [(-1.0, 0.5), (0.0, 0.0), (1.5, -1.0), (3.0, -2.0)]
    frames = np.stack([shifted(tex, dx, dy, SIZE) for dx, dy in shifts])
    frames[0] = np.clip(frames[0].astype(int) + 9 * (np.arange(SIZE) % 3), 0, 255)  # noise
    config = MRCConfig.robust()
    probe = probe_fb_threshold(frames[1], frames, 1, _grid(), config)
    assert sorted(probe.tracks) == [0, 2] and probe.threshold == config.fb_max_error
    tracker = ReferenceTracker(frames[1], config.replace(fb_max_error=threshold))
    first = probe.first_pass(threshold)
    for m in (0, 2):
        own = tracker.track(frames[m], _grid(), initial=_grid(), max_level=0)
        for name in ("points", "flow", "tracked", "fb_error"):
            assert getattr(first[m], name).tobytes() == getattr(own, name).tobytes(), name
    assert first[0].tracked.sum() < probe.tracks[0].tracked.sum() or threshold == 1.0
    assert probe.first_pass(None) == {}


@pytest.mark.parametrize("from_reference", [False, True], ids=["cold-next", "warm-next"])
def test_track_contrasted_with_the_probes_first_pass_is_bit_for_bit_the_same(tex, from_reference):
    from mrc.engine.fb_threshold import probe_fb_threshold
    from mrc.engine.tracking import track_contrasted

    shifts = [(-2.0, 1.0), (-1.0, 0.5), (0.0, 0.0), (1.5, -1.0), (16.5, 12.0)]
    frames = np.stack([shifted(tex, dx, dy, SIZE) for dx, dy in shifts])
    config = MRCConfig.robust().replace(lk_warm_from_reference=from_reference)
    probe = probe_fb_threshold(frames[2], frames, 2, _grid(), config)
    want = track_contrasted(ReferenceTracker(frames[2], config), frames, 2, _grid())
    log = _CallLog(ReferenceTracker(frames[2], config))
    got = track_contrasted(log, frames, 2, _grid(), first_pass=probe.first_pass(1.0))
    for a, b in zip(want, got, strict=True):
        assert a.tobytes() == b.tobytes()
    # Frames 1 and 3 are not tracked again; 0 and 4 are (4 retries its failed warm tracks).
    n = len(_grid())
    assert (n, True, 0) in log.calls
    assert len([c for c in log.calls if c[0] == n]) == 2
    with pytest.raises(InputError, match=r"first_pass\[3\] has 64 points, expected 63"):
        track_contrasted(log, frames, 2, _grid()[1:], first_pass=probe.first_pass(1.0))

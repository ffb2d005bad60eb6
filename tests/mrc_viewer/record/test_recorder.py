"""The run recorder (mrc_viewer/record/recorder.py): the order it logs frames in."""

from __future__ import annotations

import dataclasses
import re
from collections import defaultdict
from pathlib import Path

import pyarrow as pa
import pytest
import rerun as rr

from mrc.confidence import ConfidencePolicy
from mrc.io import load_sequence
from mrc_viewer.record.entities import LIVE_IMAGE, LOGS, LOOP_MS, SUMMARY, MethodPaths
from mrc_viewer.record.recorder import FITTED, SET_UP, RunRecorder
from mrc_viewer.record.sinks import file_recording

pytestmark = pytest.mark.usefixtures("rerun_strict_mode")

# Series of wall times (they differ between any two runs; the recording's start time too),
# and the texts that quote them.
_TIMED = ("/timing_ms/", LOOP_MS, "/__properties")
_QUOTES_TIMES = (LOGS, SUMMARY)


def _rows(path: Path) -> tuple[dict[str, list], list[int]]:
    """Every row of the recording by entity, as ``(frame, time, values)`` sorted (the
    wall-time series left out; in the log and the summary, which quote wall times, every
    decimal number reads ``#``), and the frames of ``/live/image`` in the order the file
    holds them."""
    rows: dict[str, list] = defaultdict(list)
    order: list[int] = []
    for chunk in rr.chunk.RrdReader(path).stream():
        entity = chunk.entity_path
        batch = chunk.to_record_batch()
        names = batch.schema.names
        n = batch.num_rows
        frames = batch.column("frame").to_pylist() if "frame" in names else [-1] * n
        times = batch.column("time").to_pylist() if "time" in names else [None] * n
        if entity == LIVE_IMAGE:
            order += frames
        if any(t in entity for t in _TIMED):
            continue
        values = {k: batch.column(k).to_pylist() for k in names
                  if k not in ("frame", "time") and not k.startswith("rerun.controls")
                  and not pa.types.is_timestamp(batch.column(k).type)
                  and not pa.types.is_duration(batch.column(k).type)}
        for r in range(n):
            row = repr({k: v[r] for k, v in values.items()})
            if entity in _QUOTES_TIMES:
                row = re.sub(r"\d+\.\d+", "#", row)
            rows[entity].append((frames[r], str(times[r]), row))
    return {e: sorted(r) for e, r in rows.items()}, order


def test_first_live_frame_early_logs_the_same_rows(phantom_dir: Path, tmp_path: Path) -> None:
    """The first live frame logged before the contrasted frames before it (the default)
    gives every row that logging in order gives, at the same frames: roadmaps, the lost
    banner and the low-confidence badge and their clears, series, log lines. The small
    phantom's contrast comes first (frames 0-13); its last contrasted frame is blanked (lost),
    and the alarm's X is set so the first live frame is low-confidence and the training
    frames are not: logged out of order, each frame must still clear what the frame before
    it drew, and no frame what it did not."""
    seq = load_sequence(phantom_dir)
    cf = tuple(seq.contrast_frames)
    first_live = max(cf) + 1
    assert cf == tuple(range(first_live)), "the test needs a phantom whose contrast comes first"
    frames = seq.frames.copy()
    frames[first_live - 1] = int(frames[first_live - 1].mean())  # no texture: lost
    seq = dataclasses.replace(seq, frames=frames)
    policy = ConfidencePolicy(threshold_mm=0.1, hold_frames=0)
    out: dict[bool, tuple[dict, list[int]]] = {}
    steps: dict[bool, list] = {}
    for early in (True, False):
        path = tmp_path / f"early-{early}.rrd"
        with file_recording(path) as rec:
            recorder = RunRecorder(
                seq, reference=seq.reference, contrast_frames=cf, mask=seq.mask,
                fov_mask=seq.fov_mask, method="mrc", config=None, recording=rec,
                confidence=policy, first_live_early=early)
            steps[early] = list(recorder.steps())
        out[early] = _rows(path)
        res = recorder.loop.result("mrc")
        assert res.lost[first_live - 1] and not res.lost[first_live]
        assert res.low_confidence[first_live] and not res.low_confidence[: first_live - 1].any()
    (early_rows, early_order), (in_order_rows, in_order) = out[True], out[False]
    n = seq.n_frames
    assert steps[False] == [SET_UP, FITTED, *range(n)]
    assert steps[True] == [SET_UP, FITTED, first_live, *range(first_live),
                           *range(first_live + 1, n)]
    assert in_order == list(range(n))
    assert early_order == [first_live, *range(first_live), *range(first_live + 1, n)]
    paths = MethodPaths("mrc")
    for entity in (paths.lost, paths.low_confidence, paths.roadmap):
        assert early_rows[entity] == in_order_rows[entity], entity
    assert early_rows.keys() == in_order_rows.keys()
    for entity, rows in in_order_rows.items():
        assert early_rows[entity] == rows, entity
    lost_frames = [f for f, _, _ in in_order_rows[paths.lost]]
    assert first_live - 1 in lost_frames and first_live in lost_frames  # drawn, then cleared
    badge_frames = [f for f, _, _ in in_order_rows[paths.low_confidence]]
    assert first_live in badge_frames and not set(badge_frames) & set(range(first_live))


def test_set_up_reaches_the_stream_before_learning(phantom_dir: Path) -> None:
    """:data:`SET_UP` comes before any method is fitted: a live stream flushed there holds
    the blueprint, the run's document and the reference before the learning starts."""
    seq = load_sequence(phantom_dir)
    rec = rr.RecordingStream("mrc-test", recording_id="set-up")
    stream = rec.memory_recording()
    recorder = RunRecorder(
        seq, reference=seq.reference, contrast_frames=seq.contrast_frames, mask=seq.mask,
        fov_mask=seq.fov_mask, method="mrc", config=None, recording=rec)
    steps = recorder.steps()
    assert next(steps) == SET_UP
    assert not recorder.loop.fitted  # nothing learnt yet
    rec.flush()
    assert len(stream.drain_as_bytes()) > 0
    assert next(steps) == FITTED and recorder.loop.fitted
    steps.close()

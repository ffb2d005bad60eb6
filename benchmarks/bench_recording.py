"""Speed and size of MRC review recordings (``mrc-viewer run``), lossless and JPEG.

Run on demand (not part of the tests)::

    .venv/bin/python benchmarks/bench_recording.py                 # 512 phantom, 100 frames
    .venv/bin/python benchmarks/bench_recording.py --frames 200 --modes png raw jpeg85
    .venv/bin/python benchmarks/bench_recording.py --modes png --confidence on off

For each image mode it records the same phantom run (fit, predict every frame, log every
entity, write the ``.rrd``) through :func:`mrc_viewer.record_run` and reports the median
wall time of one frame of the loop (compensation + logging), the frames per second that
implies, the time to the finished file (including the final flush and the scoring of MD
and R against the phantom's truth), the CPU time of the whole process per frame (all its
threads: steadier than wall time on a shared machine) and the file size per 100 frames.
Modes: ``png`` (lossless, the default of ``mrc-viewer run``), ``raw`` (lossless,
uncompressed image) and ``jpegQ`` (``--jpeg Q``). ``--confidence on off`` records each
mode with and without the expected error and its alarm (``--no-confidence``), to show what
they add to a frame.
"""

from __future__ import annotations

import argparse
import json
import platform
import tempfile
import time
from pathlib import Path

import numpy as np

from mrc.io import load_sequence
from mrc.phantom import load_truth, make_phantom, write_phantom
from mrc_viewer.record.recorder import record_run
from mrc_viewer.record.sinks import file_recording


def record_once(folder: Path, mode: str, confidence: bool, r: int) -> dict:
    """One recording of the phantom: loop and end-to-end ms per frame, MiB per 100 frames."""
    seq = load_sequence(folder)
    truth = load_truth(folder)
    jpeg = int(mode[4:]) if mode.startswith("jpeg") else None
    lossless = mode if jpeg is None else "png"
    out = folder.parent / f"bench-{mode}-{confidence}-{r}.rrd"
    t0, c0 = time.perf_counter(), time.process_time()
    with file_recording(out) as rec:
        summary = record_run(
            seq, reference=seq.reference, contrast_frames=seq.contrast_frames,
            mask=seq.mask, fov_mask=seq.fov_mask, method="mrc", config=None,
            recording=rec, truth=truth, jpeg_quality=jpeg, lossless=lossless,
            confidence=confidence,
        )
    row = {
        "total": (time.perf_counter() - t0) * 1e3 / seq.n_frames,
        "cpu": (time.process_time() - c0) * 1e3 / seq.n_frames,
        "loop": summary.median_loop_ms,
        "size": out.stat().st_size / 2**20 * 100 / seq.n_frames,
        "predict": summary.methods[0].median_ms,
    }
    out.unlink()
    return row


def bench(folder: Path, configs: list[tuple[str, bool]], repeats: int) -> list[dict]:
    """Medians per (mode, confidence); the configurations are interleaved within each
    repeat, so a change of machine load hits them alike."""
    runs: dict[tuple[str, bool], list[dict]] = {c: [] for c in configs}
    for r in range(repeats):
        for mode, confidence in configs:
            runs[(mode, confidence)].append(record_once(folder, mode, confidence, r))
    rows = []
    for (mode, confidence), got in runs.items():
        ms = float(np.median([g["loop"] for g in got]))
        rows.append({
            "mode": mode,
            "confidence": "on" if confidence else "off",
            "loop_ms_per_frame": round(ms, 2),
            "loop_fps": round(1e3 / ms, 1),
            "predict_ms_per_frame": round(float(np.median([g["predict"] for g in got])), 2),
            "end_to_end_ms_per_frame": round(float(np.median([g["total"] for g in got])), 2),
            "cpu_ms_per_frame": round(float(np.median([g["cpu"] for g in got])), 2),
            "MiB_per_100_frames": round(float(np.median([g["size"] for g in got])), 2),
        })
    return rows


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--size", type=int, default=512, choices=(512, 1024))
    ap.add_argument("--frames", type=int, default=100)
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--modes", nargs="+", default=["png", "raw", "jpeg85"])
    ap.add_argument("--confidence", nargs="+", choices=("on", "off"), default=["on"],
                    help="record with the expected error (on, the default), without, or both")
    args = ap.parse_args()
    ph = make_phantom(seed=0, size=args.size, n_frames=args.frames, n_contrast=14)
    with tempfile.TemporaryDirectory() as tmp:
        folder = write_phantom(ph, Path(tmp) / f"phantom{args.size}")
        configs = [(mode, c == "on") for mode in args.modes for c in args.confidence]
        rows = bench(folder, configs, args.repeats)
    print(json.dumps({
        "machine": platform.platform(), "size": args.size, "frames": args.frames,
        "repeats": args.repeats, "results": rows,
    }, indent=2))
    print(f"\n{'mode':8s} {'conf':>4s} {'loop ms/frame':>14s} {'fps':>6s} {'predict ms':>11s} "
          f"{'end-to-end ms':>14s} {'CPU ms':>7s} {'MiB/100 frames':>15s}")
    for r in rows:
        print(f"{r['mode']:8s} {r['confidence']:>4s} {r['loop_ms_per_frame']:14.2f} "
              f"{r['loop_fps']:6.1f} "
              f"{r['predict_ms_per_frame']:11.2f} {r['end_to_end_ms_per_frame']:14.2f} "
              f"{r['cpu_ms_per_frame']:7.2f} "
              f"{r['MiB_per_100_frames']:15.2f}")


if __name__ == "__main__":
    main()

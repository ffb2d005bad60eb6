"""Speed and size of MRC review recordings (``mrc-viewer run``), lossless and JPEG.

Run on demand (not part of the tests)::

    .venv/bin/python benchmarks/bench_recording.py                 # 512 phantom, 100 frames
    .venv/bin/python benchmarks/bench_recording.py --frames 200 --modes png raw jpeg85

For each image mode it records the same phantom run (fit, predict every frame, log every
entity, write the ``.rrd``) through :func:`mrc_viewer.record_run` and reports the median
wall time of one frame of the loop (compensation + logging), the frames per second that
implies, the time to the finished file (including the final flush and the scoring of MD
and R against the phantom's truth) and the file size per 100 frames. Modes: ``png``
(lossless, the default of ``mrc-viewer run``), ``raw`` (lossless, uncompressed image) and
``jpegQ`` (``--jpeg Q``).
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
from mrc_viewer.recording import record_run
from mrc_viewer.sinks import file_recording


def bench_mode(folder: Path, mode: str, repeats: int) -> dict:
    seq = load_sequence(folder)
    truth = load_truth(folder)
    jpeg = int(mode[4:]) if mode.startswith("jpeg") else None
    lossless = mode if jpeg is None else "png"
    loop, total, sizes = [], [], []
    for r in range(repeats):
        out = folder.parent / f"bench-{mode}-{r}.rrd"
        t0 = time.perf_counter()
        with file_recording(out) as rec:
            summary = record_run(
                seq, reference=seq.reference, contrast_frames=seq.contrast_frames,
                mask=seq.mask, fov_mask=seq.fov_mask, method="mrc", config=None,
                recording=rec, truth=truth, jpeg_quality=jpeg, lossless=lossless,
            )
        total.append((time.perf_counter() - t0) * 1e3 / seq.n_frames)
        loop.append(summary.median_loop_ms)
        sizes.append(out.stat().st_size / 2**20 * 100 / seq.n_frames)
        predict = summary.methods[0].median_ms
        out.unlink()
    ms = float(np.median(loop))
    return {
        "mode": mode,
        "loop_ms_per_frame": round(ms, 2),
        "loop_fps": round(1e3 / ms, 1),
        "predict_ms_per_frame": round(predict, 2),
        "end_to_end_ms_per_frame": round(float(np.median(total)), 2),
        "MiB_per_100_frames": round(float(np.median(sizes)), 2),
    }


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--size", type=int, default=512, choices=(512, 1024))
    ap.add_argument("--frames", type=int, default=100)
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--modes", nargs="+", default=["png", "raw", "jpeg85"])
    args = ap.parse_args()
    ph = make_phantom(seed=0, size=args.size, n_frames=args.frames, n_contrast=14)
    with tempfile.TemporaryDirectory() as tmp:
        folder = write_phantom(ph, Path(tmp) / f"phantom{args.size}")
        rows = [bench_mode(folder, mode, args.repeats) for mode in args.modes]
    print(json.dumps({
        "machine": platform.platform(), "size": args.size, "frames": args.frames,
        "repeats": args.repeats, "results": rows,
    }, indent=2))
    print(f"\n{'mode':8s} {'loop ms/frame':>14s} {'fps':>6s} {'predict ms':>11s} "
          f"{'end-to-end ms':>14s} {'MiB/100 frames':>15s}")
    for r in rows:
        print(f"{r['mode']:8s} {r['loop_ms_per_frame']:14.2f} {r['loop_fps']:6.1f} "
              f"{r['predict_ms_per_frame']:11.2f} {r['end_to_end_ms_per_frame']:14.2f} "
              f"{r['MiB_per_100_frames']:15.2f}")


if __name__ == "__main__":
    main()

"""Time to export a run as PNG frames and as an MP4 cine (``mrc-viewer export``).

Run on demand (not part of the tests)::

    .venv/bin/python benchmarks/bench_exports.py                   # the 60-frame demo
    .venv/bin/python benchmarks/bench_exports.py --repeats 5 --side-by-side 2

It writes the demo phantom (seed 0, 60 frames of 512x512), runs MRC on it (``mrc
compensate``'s :func:`mrc.run.run_sequence` + :func:`mrc.io.runs.save_run`), then
times, end to end from the saved ``OUT.npz``: preparing the export (loading the run,
windowing the whole sequence), the PNG folder (render, encode, write, rename) and the MP4
(render, encode, read back, rename). Reports the median over ``--repeats`` and the sizes.
``--side-by-side N`` tiles the same run N times (as N methods side by side would be).
"""

from __future__ import annotations

import argparse
import json
import platform
import shutil
import statistics
import tempfile
import time
from pathlib import Path

from mrc.io import load_sequence
from mrc.io.runs import save_run
from mrc.phantom import make_phantom, write_phantom
from mrc.run import run_sequence
from mrc_viewer.exports import export_mp4, export_png_frames, prepare_export


def _median_time(fn, repeats: int) -> tuple[float, object]:
    times, result = [], None
    for _ in range(repeats):
        t0 = time.perf_counter()
        result = fn()
        times.append(time.perf_counter() - t0)
    return statistics.median(times), result


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--frames", type=int, default=60)
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--side-by-side", type=int, default=1, metavar="N")
    parser.add_argument("--style", choices=("outline", "fill"), default="outline")
    parser.add_argument("--json", default=None, help="also write the results here")
    args = parser.parse_args(argv)

    with tempfile.TemporaryDirectory() as tmp:
        folder = Path(tmp) / "demo"
        write_phantom(make_phantom(seed=0, n_frames=args.frames), folder)
        seq = load_sequence(folder)
        run = run_sequence(seq.frames, reference=seq.reference, contrast_frames=seq.contrast_frames,
                           mask=seq.mask, fov_mask=seq.fov_mask,
                           pixel_spacing_mm=seq.pixel_spacing_mm)
        run_path = save_run(Path(tmp) / "run.npz", run, pixel_spacing_mm=seq.pixel_spacing_mm)
        runs = [run_path] * args.side_by_side

        t_prep, plan = _median_time(lambda: prepare_export(runs, seq, style=args.style),
                                    args.repeats)

        def png():
            out = Path(tmp) / "png"
            shutil.rmtree(out, ignore_errors=True)
            return export_png_frames(runs, seq, out, style=args.style)

        def mp4():
            return export_mp4(runs, seq, Path(tmp) / "cine.mp4", style=args.style)

        t_png, paths = _median_time(png, args.repeats)
        t_mp4, mp4_path = _median_time(mp4, args.repeats)
        n = len(plan.indices)
        h, w = plan.render(0).shape[:2]
        result = {
            "frames": n,
            "image": f"{w}x{h}",
            "side_by_side": args.side_by_side,
            "style": args.style,
            "prepare_s": round(t_prep, 3),
            "png_s": round(t_png, 3),
            "png_ms_per_frame": round(t_png * 1e3 / n, 1),
            "png_MiB": round(sum(p.stat().st_size for p in paths) / 2**20, 2),
            "mp4_s": round(t_mp4, 3),
            "mp4_ms_per_frame": round(t_mp4 * 1e3 / n, 1),
            "mp4_MiB": round(mp4_path.stat().st_size / 2**20, 2),
            "machine": f"{platform.machine()}, {platform.python_version()}",
        }
    print(json.dumps(result, indent=2))
    if args.json:
        Path(args.json).write_text(json.dumps(result, indent=2) + "\n")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

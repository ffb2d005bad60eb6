"""Fuzz the readers by hand: N mutated files through ``mrc.io.load_sequence``.

Seeds (small, written to a temporary folder): DICOM native 8-bit and 12-in-16-bit, RLE,
JPEG Baseline (frames encoded by OpenCV), the first frames of the shared JPEG Lossless
and JPEG Baseline runs (when /work/shared/data is there), PNG 8/16-bit, JPEG, multi-page
TIFF, BMP, GIF and ``.npy``. Each input is one seed with 1 to 4 random mutations (byte
flips, insertions, deletions, truncation; ``tests/bad_inputs.py``). An input ends as a
sequence, or as one :class:`~mrc.errors.MRCError` line; anything else is counted as a
traceback, an input that runs past ``--timeout`` as a hang, and whatever reaches the
terminal (fd 2) is counted too.

Run::

    .venv/bin/python benchmarks/bench_fuzz.py --n 10000

Prints one line per format and a total; exit code 1 if any traceback or hang.
"""

from __future__ import annotations

import argparse
import collections
import os
import resource
import signal
import sys
import tempfile
import threading
import time
import warnings
from pathlib import Path

import cv2
import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tests"))

from bad_inputs import (
    dicom_dataset,
    jpeg_baseline_dicom,
    mutate,
    random_frames,
    random_mutations,
    save_dicom,
)

from mrc.errors import MRCError
from mrc.io import load_sequence

SHARED = Path("/work/shared/data")
SHARED_RUNS = {
    "jpeg-lossless-shared.dcm": SHARED / "xa" / "XA-MONO2-8-12x-catheter.dcm",
    "jpeg-baseline-shared.dcm": SHARED / "xa-rca-fodicom" / "HasFragmentSequence.dcm",
}
IDENTIFIER = "Doe^Jane"


def _cut(path: Path, n: int = 3) -> bytes:
    """The first `n` compressed frames of a shared run, re-encapsulated as they are."""
    import pydicom
    from pydicom.encaps import encapsulate, generate_frames

    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        ds = pydicom.dcmread(path)
        total = int(ds.get("NumberOfFrames", 1) or 1)
        gen = generate_frames(ds.PixelData, number_of_frames=total)
        ds.PixelData = encapsulate([next(gen) for _ in range(min(n, total))])
        ds.NumberOfFrames = min(n, total)
        ds.PatientName = IDENTIFIER
        with tempfile.TemporaryDirectory() as tmp:
            out = Path(tmp) / "cut.dcm"
            ds.save_as(out, enforce_file_format=True)
            return out.read_bytes()


def make_seeds(folder: Path) -> dict[str, bytes]:
    """Name (with the extension that picks the reader) -> bytes of a valid input."""
    from PIL import Image
    from pydicom.uid import RLELossless

    seeds: dict[str, bytes] = {}
    arr8 = random_frames(3, 24, 20, seed=1)
    arr12 = random_frames(3, 24, 20, bits=12, seed=2)
    seeds["native8.dcm"] = save_dicom(
        dicom_dataset(arr8, FrameTime="33", PixelSpacing=["0.2", "0.2"], PatientName=IDENTIFIER),
        folder / "n8.dcm").read_bytes()
    seeds["native12.dcm"] = save_dicom(
        dicom_dataset(arr12, bits_stored=12, PatientName=IDENTIFIER, RescaleSlope="2",
                      RescaleIntercept="-10"), folder / "n12.dcm").read_bytes()
    ds = dicom_dataset(arr8, PatientName=IDENTIFIER)
    ds.compress(RLELossless, arr8)
    seeds["rle.dcm"] = save_dicom(ds, folder / "rle.dcm").read_bytes()
    seeds["jpeg-baseline.dcm"] = jpeg_baseline_dicom(
        folder / "jb.dcm", random_frames(2, 32, 32, seed=3), PatientName=IDENTIFIER
    ).read_bytes()
    for name, path in SHARED_RUNS.items():
        if path.is_file():
            seeds[name] = _cut(path)
    img = random_frames(1, 24, 20, seed=4)[0]
    for name, ext, image in (("png8.png", ".png", img), ("png16.png", ".png",
                             img.astype(np.uint16) * 257), ("jpeg.jpg", ".jpg", img),
                             ("bmp.bmp", ".bmp", img)):
        ok, buf = cv2.imencode(ext, image)
        assert ok
        seeds[name] = buf.tobytes()
    ok, buf = cv2.imencodemulti(".tif", [img, 255 - img])
    assert ok
    seeds["pages.tif"] = buf.tobytes()
    gif = folder / "a.gif"
    frames = [Image.fromarray(img), Image.fromarray(255 - img)]
    frames[0].save(gif, save_all=True, append_images=frames[1:])
    seeds["anim.gif"] = gif.read_bytes()
    np.save(folder / "a.npy", arr12)
    seeds["array.npy"] = (folder / "a.npy").read_bytes()
    return seeds


class _Timeout(Exception):
    pass


def _alarm(_signum, _frame):
    raise _Timeout


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--n", type=int, default=10_000, help="mutated inputs (default 10000)")
    parser.add_argument("--seed", type=int, default=0, help="random seed")
    parser.add_argument("--timeout", type=float, default=10.0, help="seconds per input")
    parser.add_argument("--keep", default=None,
                        help="folder: keep a copy of the input being read (last.* there), to "
                        "find the input that crashed the process")
    args = parser.parse_args(argv)

    rng = np.random.default_rng(args.seed)
    work = Path(tempfile.mkdtemp(prefix="mrc-fuzz-"))
    seeds = make_seeds(work)
    names = sorted(seeds)
    counts: dict[str, collections.Counter] = {n: collections.Counter() for n in names}
    examples: dict[str, str] = {}
    signal.signal(signal.SIGALRM, _alarm)

    last = [time.monotonic()]

    def watchdog() -> None:  # a decoder stuck in C never sees SIGALRM
        while True:
            time.sleep(1.0)
            if time.monotonic() - last[0] > 6 * args.timeout:
                os.write(1, b"bench_fuzz: an input hung in native code; stopping\n")
                os._exit(3)

    threading.Thread(target=watchdog, daemon=True).start()
    err_file = tempfile.TemporaryFile()
    saved = os.dup(2)
    os.dup2(err_file.fileno(), 2)
    t0 = time.perf_counter()
    try:
        for i in range(args.n):
            name = names[i % len(names)]
            data = seeds[name]
            path = work / f"in-{i % 50}-{name}"
            mutated = mutate(data, random_mutations(rng, len(data)))
            path.write_bytes(mutated)
            if args.keep:
                Path(args.keep, f"last-{name}").write_bytes(mutated)
                Path(args.keep, "last.txt").write_text(f"{i} {name}\n")
            last[0] = time.monotonic()
            signal.setitimer(signal.ITIMER_REAL, args.timeout)
            try:
                with warnings.catch_warnings():
                    warnings.simplefilter("error")
                    load_sequence(path)
                counts[name]["loaded"] += 1
            except _Timeout:
                counts[name]["hang"] += 1
            except MRCError as exc:
                text = str(exc)
                if "\n" in text or IDENTIFIER in text:
                    counts[name]["bad message"] += 1
                    examples.setdefault(f"{name} bad message", text[:300])
                else:
                    counts[name]["refused"] += 1
            except Exception as exc:  # what the readers must never let out
                counts[name]["traceback"] += 1
                examples.setdefault(f"{name} {type(exc).__name__}", str(exc)[:300])
            finally:
                signal.setitimer(signal.ITIMER_REAL, 0)
    finally:
        os.dup2(saved, 2)
        os.close(saved)
    wall = time.perf_counter() - t0
    err_file.seek(0)
    stderr_text = err_file.read().decode("utf-8", "replace")
    stderr_lines = [ln for ln in stderr_text.splitlines() if ln.strip()]

    total = collections.Counter()
    for name in names:
        c = counts[name]
        total.update(c)
        print(f"{name:26s} {sum(c.values()):6d} inputs: {c['loaded']:5d} loaded, "
              f"{c['refused']:5d} refused in one line, {c['traceback']} tracebacks, "
              f"{c['hang']} hangs, {c['bad message']} bad messages")
    peak_mb = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
    print(f"total {sum(total.values())} inputs in {wall:.0f} s: {total['loaded']} loaded, "
          f"{total['refused']} refused, {total['traceback']} tracebacks, {total['hang']} hangs, "
          f"{total['bad message']} bad messages; {len(stderr_lines)} lines reached stderr "
          f"({stderr_text.count('Traceback')} tracebacks); peak RSS {peak_mb:.0f} MB")
    for key, text in examples.items():
        print(f"  example {key}: {text}")
    for line in stderr_lines[:5]:
        print(f"  stderr: {line[:200]}")
    bad = total["traceback"] + total["hang"] + total["bad message"]
    return 1 if bad or "Traceback" in stderr_text else 0


if __name__ == "__main__":
    sys.exit(main())

"""The two targets of issue 15: DICOMweb retrieval against reading from disk, and SEG writing.

1. Retrieval: the shared 96-frame RCA run is uploaded to a throw-away Orthanc on 127.0.0.1
   (tests/_orthanc.py). Timed, each ``--repeats`` times (medians reported):

   - ``disk``: ``load_sequence(FILE)``;
   - ``transfer``: the WADO-RS GET of the instance alone, bytes into memory;
   - ``dicomweb cold``: ``load_sequence("dicomweb:...")`` with an empty cache (QIDO
     checks, WADO-RS, cache write, decode);
   - ``dicomweb warm``: the same with the instance already cached.

   Target: cold <= 1.5 x (disk + transfer).
2. SEG: ``build_segmentation`` + writing the file for 96 frames of 512x512 (masks of the
   size of a real roadmap, 3 % of the image). Target: < 2 s.

Usage: ``python benchmarks/bench_pacs.py [--repeats 5]``. Needs Orthanc and its DICOMweb
plugin for part 1 (``make pacs``); part 2 runs without them.
"""

from __future__ import annotations

import argparse
import shutil
import statistics
import sys
import tempfile
import time
import warnings
from pathlib import Path

import numpy as np
import pydicom

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "tests"))
RCA = ROOT.parent / "shared" / "data" / "xa-rca-fodicom" / "HasFragmentSequence.dcm"


def _median_s(fn, repeats: int) -> float:
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t0)
    return statistics.median(times)


def bench_retrieval(repeats: int, tmp: Path) -> None:
    from _orthanc import orthanc_missing, running_orthanc, upload

    from mrc.io import load_sequence
    from mrc.pacs import find_series
    from mrc.pacs.dicomweb import connect

    reason = orthanc_missing()
    if reason:
        print(f"retrieval: skipped ({reason})")
        return
    with running_orthanc(tmp / "orthanc") as server:
        upload(server, RCA)
        (series,) = [s for s in find_series(server.dicomweb) if s.n_frames == 96]
        conn = connect(server.dicomweb)
        inst = conn.client.search_for_instances(
            study_instance_uid=series.address.study_uid,
            series_instance_uid=series.address.series_uid,
        )
        sop = inst[0]["00080018"]["Value"][0]
        url = f"{series.spec[len('dicomweb:'):]}/instances/{sop}"
        accept = 'multipart/related; type="application/dicom"; transfer-syntax=*'

        def transfer() -> None:
            r = conn.session.get(url, headers={"Accept": accept}, timeout=60)
            r.raise_for_status()
            assert len(r.content) > 1_000_000

        load_sequence(RCA)  # imports and decoders warmed up for every variant
        disk = _median_s(lambda: load_sequence(RCA), repeats)
        wire = _median_s(transfer, repeats)
        cache = tmp / "cache"

        def cold() -> None:
            shutil.rmtree(cache, ignore_errors=True)
            from mrc.pacs import load_dicomweb_sequence

            load_dicomweb_sequence(series.spec, cache_dir=cache, progress=lambda *a: None)

        cold_s = _median_s(cold, repeats)
        from mrc.pacs import load_dicomweb_sequence

        warm_s = _median_s(
            lambda: load_dicomweb_sequence(series.spec, cache_dir=cache), repeats)
    ratio = cold_s / (disk + wire)
    print(f"retrieval of the 96-frame run ({RCA.stat().st_size / 1e6:.1f} MB, JPEG baseline), "
          f"median of {repeats}:")
    print(f"  disk {disk:.3f} s | transfer {wire:.3f} s | dicomweb cold {cold_s:.3f} s | "
          f"dicomweb warm {warm_s:.3f} s")
    print(f"  cold / (disk + transfer) = {ratio:.2f} (target <= 1.5: "
          f"{'met' if ratio <= 1.5 else 'NOT met'})")


def bench_seg(repeats: int, tmp: Path) -> None:
    from mrc.pacs.dicom_out import build_segmentation

    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        ds = pydicom.dcmread(RCA, stop_before_pixels=True)
    rng = np.random.default_rng(0)
    masks = np.zeros((96, 512, 512), bool)
    for t in range(96):  # a blob moving a little, ~3 % of the image
        y, x = 200 + int(rng.integers(-5, 5)), 250 + int(rng.integers(-5, 5))
        masks[t, y:y + 60, x - 40:x + 90] = True
    build_segmentation(ds, masks[:1].repeat(96, 0))  # highdicom imported and warmed up

    def write() -> None:
        seg = build_segmentation(ds, masks, pixel_spacing_mm=0.3)
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            seg.save_as(tmp / "seg.dcm", enforce_file_format=True)

    build = _median_s(lambda: build_segmentation(ds, masks), repeats)
    total = _median_s(write, repeats)
    size = (tmp / "seg.dcm").stat().st_size / 1e6
    print(f"SEG of 96 frames 512x512, median of {repeats}: build {build:.3f} s, build + write "
          f"{total:.3f} s ({size:.1f} MB) (target < 2 s: {'met' if total < 2 else 'NOT met'})")


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--repeats", type=int, default=5)
    args = parser.parse_args(argv)
    if not RCA.is_file():
        print(f"shared data not available: {RCA}")
        return 1
    with tempfile.TemporaryDirectory(prefix="bench-pacs-") as tmp:
        bench_retrieval(args.repeats, Path(tmp))
        bench_seg(args.repeats, Path(tmp))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

"""The whole tree in the automatic mask: the reference's segmentation against the fused one.

On phantoms whose contrast fills the tree from the catheter tip outward
(``make_phantom(filling_frames=...)``, exact truth) the reference frame, at the contrast
peak, shows only the part of the tree filled by then. For every phantom this prints and
writes, for the automatic mask of the reference alone (``reference``, what ``--mask auto``
gives) and with the filled phase fused in (``fused-N``, ``--mask-fuse N``,
:func:`mrc.auto.fuse_filled_phase`):

- ``tree_share``: the share of the true tree's centerline (the reference's true mask) within
  2 px of the mask;
- ``stray_share``: the share of the mask's pixels farther than 2 px from the true tree;
- the live frames' mean MD (mm, against the true masks) of the static roadmap and of MRC
  (robust preset; ``md_mm``, ``method``) with that mask;
- the time the mask took (segmentation, and fusion).

``filling_frames 0`` (the whole tree at once) is the control. With ``--heart-rate`` the
phantoms also beat, and the method is the gated one with the phantom's R waves (the
``md`` column is then the gated method's). Times are from this machine: compare them side
by side.

Usage::

    python benchmarks/bench_mask_fuse.py [--seeds 0 1 2] [--filling 0 12] [--fuse 4 8]
        [--kinds synthetic realistic] [--heart-rate BPM] [--csv docs/results/mask_fuse.csv]
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np
from scipy import ndimage

from mrc import auto
from mrc._logs import engine_log_quiet
from mrc.config import MRCConfig
from mrc.inputs import segment_frame
from mrc.io.paths import write_csv_atomic
from mrc.metrics import centerline, score_frame
from mrc.phantom import make_phantom
from mrc.run import RunLoop

#: Distance (px) within which a mask pixel counts as on the true tree, and a true
#: centerline pixel as covered.
NEAR_PX = 2.0


def tree_shares(mask: np.ndarray, truth: np.ndarray) -> tuple[float, float]:
    """``(tree_share, stray_share)`` of ``mask`` against the true mask ``truth`` (both
    (H, W) bool): the true centerline within :data:`NEAR_PX` of the mask, and the mask's
    pixels farther than that from the true mask."""
    to_mask = ndimage.distance_transform_edt(~mask)
    to_truth = ndimage.distance_transform_edt(~truth)
    cl = centerline(truth)
    tree = float((to_mask[cl] <= NEAR_PX).mean()) if cl.any() else float("nan")
    stray = float((to_truth[mask] > NEAR_PX).mean()) if mask.any() else float("nan")
    return tree, stray


def live_md(ph, mask: np.ndarray) -> tuple[float, float]:
    """Mean live MD (mm) of the static roadmap ``mask`` and of MRC (robust) run with it,
    or of the gated method (robust preset, the phantom's R waves) when ``ph`` beats."""
    method = "mrc" if ph.cardiac_phase is None else "gated"
    live = [i for i in range(len(ph.frames)) if not ph.contrast[i]]
    static = np.mean([score_frame(ph.true_masks[i], mask,
                                  pixel_spacing_mm=ph.pixel_spacing_mm).md for i in live])
    loop = RunLoop(
        ph.frames, reference=ph.reference, contrast_frames=ph.contrast_frames, mask=mask,
        methods=[method], config=MRCConfig.robust(), fov_mask=ph.fov_mask,
        pixel_spacing_mm=ph.pixel_spacing_mm, confidence=None, cardiac_phase=ph.cardiac_phase,
    )
    with engine_log_quiet(True):
        list(loop.fit())
        list(loop.predict())
    res = loop.result(method)
    md = [score_frame(ph.true_masks[i], res.masks[i], pixel_spacing_mm=ph.pixel_spacing_mm).md
          for i in live]
    return float(static), float(np.nanmean(md))


def run_phantom(seed: int, realistic: bool, filling: float, fuse: list[int],
                heart_rate: float | None = None) -> list[dict]:
    """Every mask row of one phantom (beating at ``heart_rate`` when given)."""
    ph = make_phantom(seed=seed, realistic=realistic, filling_frames=filling,
                      heart_rate_bpm=heart_rate)
    contrast = list(ph.contrast_frames)
    t0 = time.perf_counter()
    ref_mask, _, _ = segment_frame(ph.frames, ph.reference, contrast, fov_mask=ph.fov_mask)
    seg_s = time.perf_counter() - t0
    masks = [("reference", ref_mask, seg_s)]
    for n in fuse:
        t0 = time.perf_counter()
        fused = auto.fuse_filled_phase(ph.frames, ph.reference, contrast, ref_mask,
                                       fov_mask=ph.fov_mask, n_frames=n)
        masks.append((f"fused-{n}", fused.mask, seg_s + time.perf_counter() - t0))
    out = []
    for name, mask, secs in masks:
        tree, stray = tree_shares(mask, ph.reference_mask)
        static_md, md = live_md(ph, mask)
        out.append({
            "seed": seed, "kind": "realistic" if realistic else "synthetic",
            "filling_frames": filling, "heart_rate_bpm": heart_rate or 0.0, "mask": name,
            "mask_px": int(mask.sum()), "tree_share": tree, "stray_share": stray,
            "static_md_mm": static_md, "method": "mrc" if heart_rate is None else "gated",
            "md_mm": md, "mask_s": secs,
        })
    return out


def summary(rows: list[dict]) -> list[str]:
    """A markdown table: means over the seeds, by kind, filling and mask."""
    keys = sorted({(r["kind"], r["filling_frames"], r["mask"]) for r in rows},
                  key=lambda k: (k[0], k[1], k[2] != "reference", k[2]))
    beats = any(r.get("heart_rate_bpm") for r in rows)
    lines = ["| phantoms | filling frames | mask | tree share | stray share | static MD (mm) "
             f"| {'gated' if beats else 'MRC'} MD (mm) | mask time (s) |",
             "|---|---|---|---|---|---|---|---|"]
    for kind, filling, mask in keys:
        sel = [r for r in rows if (r["kind"], r["filling_frames"], r["mask"]) ==
               (kind, filling, mask)]

        def mean(field: str, sel: list[dict] = sel) -> float:
            return float(np.mean([r[field] for r in sel]))

        lines.append(
            f"| {kind} ({len(sel)}) | {filling:g} | {mask} | {mean('tree_share'):.1%} | "
            f"{mean('stray_share'):.1%} | {mean('static_md_mm'):.3f} | "
            f"{mean('md_mm'):.3f} | {mean('mask_s'):.1f} |"
        )
    return lines


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2])
    ap.add_argument("--filling", type=float, nargs="+", default=[0.0, 12.0],
                    help="make_phantom filling_frames values (default 0 12)")
    ap.add_argument("--fuse", type=int, nargs="+", default=[4, 8],
                    help="fuse_filled_phase n_frames values (default 4 8)")
    ap.add_argument("--kinds", nargs="+", choices=("synthetic", "realistic"),
                    default=["synthetic", "realistic"])
    ap.add_argument("--heart-rate", type=float, default=None,
                    help="beating phantoms at this rate; the gated method instead of MRC")
    ap.add_argument("--csv", type=Path, default=None, help="also write every row here")
    args = ap.parse_args(argv)
    rows: list[dict] = []
    t0 = time.perf_counter()
    for kind in args.kinds:
        for filling in args.filling:
            for seed in args.seeds:
                rows += run_phantom(seed, kind == "realistic", filling, args.fuse,
                                    args.heart_rate)
                print(f"  {kind} seed {seed} filling {filling:g} done "
                      f"({time.perf_counter() - t0:.0f} s)", file=sys.stderr, flush=True)
    print("\n".join(summary(rows)))
    if args.csv is not None:
        write_csv_atomic(args.csv, list(rows[0]), rows)
        print(f"wrote {args.csv}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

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
  (robust preset) with that mask;
- the time the mask took (segmentation, and fusion).

``filling_frames 0`` (the whole tree at once) is the control. Times are from this machine:
compare them side by side.

Usage::

    python benchmarks/bench_mask_fuse.py [--seeds 0 1 2] [--filling 0 12] [--fuse 4 8]
        [--kinds synthetic realistic] [--csv docs/results/mask_fuse.csv]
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
    """Mean live MD (mm) of the static roadmap ``mask`` and of MRC (robust) run with it."""
    live = [i for i in range(len(ph.frames)) if not ph.contrast[i]]
    static = np.mean([score_frame(ph.true_masks[i], mask,
                                  pixel_spacing_mm=ph.pixel_spacing_mm).md for i in live])
    loop = RunLoop(
        ph.frames, reference=ph.reference, contrast_frames=ph.contrast_frames, mask=mask,
        methods=["mrc"], config=MRCConfig.robust(), fov_mask=ph.fov_mask,
        pixel_spacing_mm=ph.pixel_spacing_mm, confidence=None,
    )
    with engine_log_quiet(True):
        list(loop.fit())
        list(loop.predict())
    res = loop.result("mrc")
    md = [score_frame(ph.true_masks[i], res.masks[i], pixel_spacing_mm=ph.pixel_spacing_mm).md
          for i in live]
    return float(static), float(np.nanmean(md))


def run_phantom(seed: int, realistic: bool, filling: float, fuse: list[int]) -> list[dict]:
    """Every mask row of one phantom."""
    ph = make_phantom(seed=seed, realistic=realistic, filling_frames=filling)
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
        static_md, mrc_md = live_md(ph, mask)
        out.append({
            "seed": seed, "kind": "realistic" if realistic else "synthetic",
            "filling_frames": filling, "mask": name, "mask_px": int(mask.sum()),
            "tree_share": tree, "stray_share": stray, "static_md_mm": static_md,
            "mrc_md_mm": mrc_md, "mask_s": secs,
        })
    return out


def summary(rows: list[dict]) -> list[str]:
    """A markdown table: means over the seeds, by kind, filling and mask."""
    keys = sorted({(r["kind"], r["filling_frames"], r["mask"]) for r in rows},
                  key=lambda k: (k[0], k[1], k[2] != "reference", k[2]))
    lines = ["| phantoms | filling frames | mask | tree share | stray share | static MD (mm) "
             "| MRC MD (mm) | mask time (s) |", "|---|---|---|---|---|---|---|---|"]
    for kind, filling, mask in keys:
        sel = [r for r in rows if (r["kind"], r["filling_frames"], r["mask"]) ==
               (kind, filling, mask)]

        def mean(field: str, sel: list[dict] = sel) -> float:
            return float(np.mean([r[field] for r in sel]))

        lines.append(
            f"| {kind} ({len(sel)}) | {filling:g} | {mask} | {mean('tree_share'):.1%} | "
            f"{mean('stray_share'):.1%} | {mean('static_md_mm'):.3f} | "
            f"{mean('mrc_md_mm'):.3f} | {mean('mask_s'):.1f} |"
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
    ap.add_argument("--csv", type=Path, default=None, help="also write every row here")
    args = ap.parse_args(argv)
    rows: list[dict] = []
    t0 = time.perf_counter()
    for kind in args.kinds:
        for filling in args.filling:
            for seed in args.seeds:
                rows += run_phantom(seed, kind == "realistic", filling, args.fuse)
                print(f"  {kind} seed {seed} filling {filling:g} done "
                      f"({time.perf_counter() - t0:.0f} s)", file=sys.stderr, flush=True)
    print("\n".join(summary(rows)))
    if args.csv is not None:
        write_csv_atomic(args.csv, list(rows[0]), rows)
        print(f"wrote {args.csv}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

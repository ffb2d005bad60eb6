"""Calibrate the expected error of :mod:`mrc.confidence` on phantom runs with truth.

For each phantom case (synthetic and realistic seeds) and each variant (clean and the
failure cases of :mod:`mrc.phantom.stress`: bulk shift, noise burst, deeper breath), MRC is
fitted with each preset and every live frame is predicted; the frame's signals and its true
MD (pixels, against the phantom's true mask) are collected. The coefficients are fitted by
non-negative least squares on the training seeds and scored on the held-out seeds:

- AUROC of the expected error for frames with true MD > 0.5 mm,
- Spearman correlation of the expected and the true error,
- share of frames with MD > 1 mm that are flagged (expected > threshold),
- share of frames with MD < 0.3 mm that are flagged by mistake.

Run (about 10-20 min on 2 cores)::

    .venv/bin/python benchmarks/calibrate_confidence.py --out mrc/data/confidence.json \
        --frames-csv docs/results/confidence_frames.csv.gz

Refit from the stored frames without running anything (seconds)::

    .venv/bin/python benchmarks/calibrate_confidence.py --out mrc/data/confidence.json \
        --from-csv docs/results/confidence_frames.csv.gz

Deterministic for the given seeds.
"""

from __future__ import annotations

import argparse
import csv
import datetime as dt
import gzip
import io
import json
import os
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
from scipy.optimize import linprog, nnls
from scipy.stats import rankdata, spearmanr

from mrc.confidence import SIGNALS, Calibration, ConfidenceAssessor, calibration_key
from mrc.config import MRCConfig
from mrc.metrics import centerline, score_frame
from mrc.phantom import make_phantom
from mrc.phantom.stress import STRESS_KINDS, stress
from mrc.run import fit_method

PRESETS = ("paper", "robust")
SEVERITIES = (1.0, 2.0)


def collect(seed: int, realistic: bool, n_frames: int, n_contrast: int) -> list[dict]:
    """Rows (one per live frame, variant and preset) of one phantom case."""
    ph = make_phantom(seed=seed, realistic=realistic, n_frames=n_frames, n_contrast=n_contrast)
    live = [i for i in range(ph.frames.shape[0]) if i not in ph.contrast_frames]
    rows = []
    variants = [("clean", 0.0)] + [(k, sev) for k in STRESS_KINDS for sev in SEVERITIES]
    for kind, severity in variants:
        if kind == "clean":
            frames, masks = ph.frames, ph.true_masks
            stressed = np.zeros(len(frames), bool)
        else:
            frames, masks, stressed = stress(
                kind,
                ph.frames,
                ph.true_masks,
                ph.true_displacement,
                live,
                seed=seed,
                severity=severity,
            )
        lines = {i: centerline(masks[i]) for i in live}
        for preset in PRESETS:
            comp = fit_method(
                "mrc",
                frames,
                reference=ph.reference,
                contrast_frames=ph.contrast_frames,
                mask=ph.reference_mask,
                config=MRCConfig.preset(preset),
                fov_mask=ph.fov_mask,
            )
            assessor = ConfidenceAssessor(comp, "mrc", calibrations={})  # signals only
            for i in live:
                t0 = time.perf_counter()
                pred = comp.predict(frames[i])
                t1 = time.perf_counter()
                sig = assessor.signals(pred)
                t2 = time.perf_counter()
                score = score_frame(
                    masks[i], pred.mask, pixel_spacing_mm=None, true_centerline=lines[i]
                )
                rows.append(
                    {
                        "case": f"{'real' if realistic else 'syn'}-{seed}",
                        "seed": seed,
                        "realistic": int(realistic),
                        "kind": kind,
                        "severity": severity,
                        "preset": preset,
                        "frame": i,
                        "stressed": int(stressed[i]),
                        "lost": int(pred.lost),
                        "md_px": score.md,
                        "spacing_mm": ph.pixel_spacing_mm,
                        "predict_ms": 1e3 * (t1 - t0),
                        "confidence_ms": 1e3 * (t2 - t1),
                        **sig,
                    }
                )
    return rows


def read_rows(path: Path) -> list[dict]:
    """Rows of a ``--frames-csv`` file, numbers parsed."""
    ints = ("seed", "realistic", "frame", "stressed", "lost")
    opener = gzip.open if path.suffix == ".gz" else open
    with opener(path, "rt", newline="", encoding="utf-8") as fh:
        rows = list(csv.DictReader(fh))
    for r in rows:
        for k, v in r.items():
            if k in ints:
                r[k] = int(v)
            elif k not in ("case", "kind", "preset", "split"):
                r[k] = float(v)
    return rows


def design(rows: list[dict]) -> np.ndarray:
    """Signal matrix (N, S), NaN as 0."""
    x = np.array([[r[s] for s in SIGNALS] for r in rows], np.float64)
    return np.nan_to_num(x, nan=0.0)


def auroc(score: np.ndarray, positive: np.ndarray) -> float:
    """Area under the ROC curve (Mann-Whitney), NaN without both classes."""
    n_pos, n_neg = int(positive.sum()), int((~positive).sum())
    if n_pos == 0 or n_neg == 0:
        return float("nan")
    ranks = rankdata(score)
    return float((ranks[positive].sum() - n_pos * (n_pos + 1) / 2) / (n_pos * n_neg))


def _finite(x: float) -> float | None:
    """Rounded, or None where undefined (JSON has no NaN)."""
    return round(float(x), 4) if np.isfinite(x) else None


def scores(rows: list[dict], expected_px: np.ndarray, threshold_mm: float) -> dict:
    """Held-out scores of an expected error against the true MD."""
    md_mm = np.array([r["md_px"] * r["spacing_mm"] for r in rows])
    exp_mm = expected_px * np.array([r["spacing_mm"] for r in rows])
    flagged = exp_mm > threshold_mm
    big, small = md_mm > 1.0, md_mm < 0.3
    return {
        "frames": len(rows),
        "frames_md_gt_1mm": int(big.sum()),
        "auroc_md_gt_0.5mm": _finite(auroc(exp_mm, md_mm > 0.5)),
        "spearman": round(float(spearmanr(exp_mm, md_mm).statistic), 4),
        "flagged_share_md_gt_1mm": round(float(flagged[big].mean()), 4) if big.any() else None,
        "flagged_share_md_lt_0.3mm": round(float(flagged[small].mean()), 4)
        if small.any()
        else None,
        "threshold_mm": threshold_mm,
    }


def quantile_fit(x: np.ndarray, y: np.ndarray, q: float) -> np.ndarray:
    """Non-negative linear quantile regression: ``argmin_b sum rho_q(y - x b)``, ``b >= 0``.

    Solved as a linear programme (HiGHS): ``x b + u - v = y`` with ``u, v >= 0`` and cost
    ``q u + (1 - q) v``.
    """
    n, p = x.shape
    cost = np.r_[np.zeros(p), np.full(n, q), np.full(n, 1.0 - q)]
    a_eq = np.c_[x, np.eye(n), -np.eye(n)]
    res = linprog(cost, A_eq=a_eq, b_eq=y, bounds=[(0, None)] * (p + 2 * n), method="highs")
    if not res.success:
        raise RuntimeError(f"quantile regression failed: {res.message}")
    return res.x[:p]


def calibrate(preset: str, train: list[dict], held: list[dict], args) -> Calibration:
    """Fit one preset's coefficients on ``train`` (``args.quantile``), score on ``held``."""
    x = np.c_[np.ones(len(train)), design(train)]
    y = np.array([r["md_px"] for r in train])
    coef = nnls(x, y)[0] if args.quantile is None else quantile_fit(x, y, args.quantile)
    cal = Calibration(
        method=calibration_key("mrc", MRCConfig.preset(preset)),
        intercept_px=float(coef[0]),
        coefficients={s: float(c) for s, c in zip(SIGNALS, coef[1:], strict=True)},
    )
    expected = cal.intercept_px + design(held) @ cal.vector()
    heldout = scores(held, expected, args.threshold_mm)
    for kind in ("clean", *STRESS_KINDS):
        sel = [j for j, r in enumerate(held) if r["kind"] == kind]
        heldout[f"kind_{kind}"] = scores([held[j] for j in sel], expected[sel], args.threshold_mm)
    heldout["median_confidence_ms"] = round(float(np.median([r["confidence_ms"] for r in held])), 3)
    heldout["median_predict_ms"] = round(float(np.median([r["predict_ms"] for r in held])), 3)
    source = (
        f"benchmarks/calibrate_confidence.py --train-seeds {args.train_seeds} "
        f"--heldout-seeds {args.heldout_seeds} --train-realistic {args.train_realistic} "
        f"--heldout-realistic {args.heldout_realistic} --frames {args.frames} "
        f"--contrast {args.contrast} --quantile {args.quantile or 'mean'}; preset {preset}; "
        "variants clean and "
        f"{', '.join(STRESS_KINDS)} at severities {SEVERITIES}; {len(train)} training and "
        f"{len(held)} held-out frames (held-out: other seeds); "
        f"{dt.datetime.now(dt.UTC):%Y-%m-%d}"
    )
    return Calibration(cal.method, cal.intercept_px, cal.coefficients, heldout, source)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--train-seeds", default="0-5", help="synthetic training seeds")
    ap.add_argument("--heldout-seeds", default="6-9", help="synthetic held-out seeds")
    ap.add_argument("--train-realistic", default="0-2")
    ap.add_argument("--heldout-realistic", default="3-4")
    ap.add_argument("--frames", type=int, default=60)
    ap.add_argument("--contrast", type=int, default=14)
    ap.add_argument("--threshold-mm", type=float, default=1.0)
    ap.add_argument("--out", type=Path, required=True, help="confidence.json to write")
    ap.add_argument("--frames-csv", type=Path, help="per-frame signals and truth (CSV)")
    ap.add_argument(
        "--from-csv", type=Path, help="refit from a --frames-csv of an earlier run (no runs)"
    )
    ap.add_argument(
        "--quantile",
        type=lambda t: None if t == "mean" else float(t),
        default=0.8,
        help="fit this quantile of the error (default 0.8: a bound the error stays under "
        "4 frames in 5); 'mean' fits the mean (NNLS)",
    )
    args = ap.parse_args(argv)

    def seeds(text: str) -> list[int]:
        a, _, b = text.partition("-")
        return list(range(int(a), int(b or a) + 1)) if text else []

    t0 = time.perf_counter()
    split = {"train": [], "heldout": []}
    if args.from_csv:
        for r in read_rows(args.from_csv):
            split[r["split"]].append(r)
    for part, syn, real in () if args.from_csv else (
        ("train", args.train_seeds, args.train_realistic),
        ("heldout", args.heldout_seeds, args.heldout_realistic),
    ):
        for realistic, text in ((False, syn), (True, real)):
            for s in seeds(text):
                rows = collect(s, realistic, args.frames, args.contrast)
                for r in rows:
                    r["split"] = part
                split[part].extend(rows)
                print(f"{part} {'real' if realistic else 'syn'}-{s}: {len(rows)} rows", flush=True)

    def usable(rows: list[dict]) -> list[dict]:
        return [r for r in rows if not r["lost"] and np.isfinite(r["md_px"])]

    train, held = usable(split["train"]), usable(split["heldout"])
    cals = []
    for preset in PRESETS:
        tr = [r for r in train if r["preset"] == preset]
        te = [r for r in held if r["preset"] == preset]
        cals.append(calibrate(preset, tr, te, args))
    doc = {"format": "mrc-confidence", "version": 1, "calibrations": [c.to_dict() for c in cals]}
    args.out.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=args.out.parent, suffix=".partial")
    with os.fdopen(fd, "w", encoding="utf-8") as fh:
        json.dump(doc, fh, indent=2)
        fh.write("\n")
    os.replace(tmp, args.out)
    if args.frames_csv and not args.from_csv:
        allrows = split["train"] + split["heldout"]
        args.frames_csv.parent.mkdir(parents=True, exist_ok=True)
        fd, tmp = tempfile.mkstemp(dir=args.frames_csv.parent, suffix=".partial")
        try:
            with os.fdopen(fd, "wb") as raw:
                # mtime=0: the same rows give the same bytes (gzip.open takes no mtime).
                binary = (
                    gzip.GzipFile(fileobj=raw, mode="wb", mtime=0)
                    if args.frames_csv.suffix == ".gz"
                    else raw
                )
                with io.TextIOWrapper(binary, encoding="utf-8", newline="") as fh:
                    w = csv.DictWriter(fh, fieldnames=list(allrows[0]))
                    w.writeheader()
                    w.writerows(allrows)
            os.replace(tmp, args.frames_csv)
        finally:
            if os.path.exists(tmp):
                os.remove(tmp)
    print(json.dumps(doc, indent=2))
    print(f"wall {time.perf_counter() - t0:.0f} s", file=sys.stderr)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

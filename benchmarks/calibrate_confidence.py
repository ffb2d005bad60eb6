"""Calibrate the expected error of :mod:`mrc.confidence` on phantom runs with truth.

For each phantom case (synthetic and realistic seeds) and each variant (clean and the
failure cases of :mod:`mrc.phantom.stress`: bulk shift, noise burst, deeper breath), each
method is fitted (MRC with each preset, ``mrc/paper`` and ``mrc/robust``; the baselines
``static``, ``wssd``, ``crd``, ``gpr``, ``dense`` with the paper preset, as the suite runs
them) and every live frame is predicted; the frame's signals and its true MD (pixels,
against the phantom's true mask) are collected. The coefficients are fitted as a quantile
(or by non-negative least squares) on the training seeds and scored on the held-out seeds:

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

Collect some methods anew and keep the other rows of an earlier CSV, and refit only
some calibrations (the others are kept from ``--out``)::

    .venv/bin/python benchmarks/calibrate_confidence.py --out mrc/data/confidence.json \
        --from-csv docs/results/confidence_frames.csv.gz --methods static,wssd,crd,gpr,dense \
        --frames-csv docs/results/confidence_frames.csv.gz

The frames a method's fallback tiers predict (every track lost: a dose cut, the tissue
out of the field) have a calibration of their own, ``"<method>/fallback"``
(:data:`mrc.confidence.FALLBACK_SUFFIX`), fitted on the same phantom seeds with every live
track taken away (``--tracks-lost``: the robust preset's tiers then move the roadmap by
one global motion, the gated method's draw the most alike library roadmap unmoved)::

    .venv/bin/python benchmarks/calibrate_confidence.py --methods mrc/robust --tracks-lost \
        --fit '' --out mrc/data/confidence.json \
        --frames-csv docs/results/confidence_frames_fallback.csv.gz
    .venv/bin/python benchmarks/calibrate_confidence.py --methods gated --tracks-lost \
        --heart-rate-bpm 70 --train-seeds 0-3 --heldout-seeds 6-7 --train-realistic 0-1 \
        --heldout-realistic 3 --fit '' --out mrc/data/confidence.json \
        --frames-csv docs/results/confidence_frames_fallback_gated.csv.gz
    .venv/bin/python benchmarks/calibrate_confidence.py --out mrc/data/confidence.json \
        --fit-fallback mrc/robust,gated --quantile 0.9 \
        --fallback-csv docs/results/confidence_frames_fallback.csv.gz \
        --fallback-csv docs/results/confidence_frames_fallback_gated.csv.gz

Deterministic for the given seeds.
"""

from __future__ import annotations

import argparse
import contextlib
import csv
import datetime as dt
import functools
import gzip
import io
import json
import os
import sys
import tempfile
import time
from collections.abc import Iterator
from pathlib import Path
from unittest import mock

import numpy as np
from scipy.optimize import linprog, nnls
from scipy.stats import rankdata, spearmanr

from mrc.confidence import (
    FALLBACK_SUFFIX,
    SIGNALS,
    Calibration,
    ConfidenceAssessor,
    load_calibration,
)
from mrc.config import MRCConfig
from mrc.engine import gated as gated_engine
from mrc.engine.checks import check_live_frame
from mrc.engine.gating import LIBRARY_FLOWS, GatingConfig
from mrc.engine.tracking import TrackResult
from mrc.errors import UnsupportedMethodError
from mrc.metrics import centerline, score_frame
from mrc.phantom import make_phantom
from mrc.phantom.stress import STRESS_KINDS, stress
from mrc.run import fit_method

PRESETS = ("paper", "robust")
#: Calibration keys (:func:`mrc.confidence.calibration_key`): MRC per preset, the baselines.
METHOD_KEYS = ("mrc/paper", "mrc/robust", "static", "wssd", "crd", "gpr", "dense", "gated")
SEVERITIES = (1.0, 2.0)
#: The training seeds also see severity 3: a method good enough to stay under 1 mm at
#: severity 2 on the training seeds leaves the fit no failures to learn from
#: (docs/CONFIDENCE.md, "Session 10"); the held-out scores stay at ``SEVERITIES``.
TRAIN_SEVERITIES = (1.0, 2.0, 3.0)


#: Where the gated method's library roadmaps come from unless ``--library-flow`` says
#: otherwise (:attr:`mrc.engine.gating.GatingConfig.library_flow`).
DEFAULT_LIBRARY_FLOW = GatingConfig().library_flow


@contextlib.contextmanager
def library_flow(flow: str | None = None) -> Iterator[None]:
    """The gated method fitted with ``GatingConfig(library_flow=flow)`` inside the block.

    :func:`mrc.run.fit_method` fits the gated method with the default
    :class:`~mrc.engine.gating.GatingConfig`; inside the block that default has
    ``library_flow=flow`` (its other fields unchanged). None or the default flow changes
    nothing.

    Parameters
    ----------
    flow : {"tracks", "vessel-dis"} or None

    Raises
    ------
    ValueError
        ``flow`` is not one of :data:`mrc.engine.gating.LIBRARY_FLOWS`.
    """
    if flow is None or flow == DEFAULT_LIBRARY_FLOW:
        yield
        return
    if flow not in LIBRARY_FLOWS:
        raise ValueError(
            f"--library-flow: expected one of {', '.join(LIBRARY_FLOWS)}, got {flow!r}"
        )
    with mock.patch.object(
        gated_engine, "GatingConfig", functools.partial(GatingConfig, library_flow=flow)
    ):
        yield


def _method_and_config(key: str) -> tuple[str, MRCConfig]:
    """The method name and configuration of a calibration key (baselines: the paper's
    preset, as ``mrc evaluate-suite`` runs them; the gated method: the default preset, as
    ``mrc compensate`` runs it on a run that times a heartbeat)."""
    name, _, preset = key.partition("/")
    if name == "gated":
        return name, MRCConfig.default()
    return name, MRCConfig.preset(preset or "paper")


def fit_case(key: str, ph, frames: np.ndarray, phase: np.ndarray | None = None):
    """The method of calibration key ``key`` fitted on a phantom case (its reference,
    contrasted frames, mask and field of view; ``frames`` may be stressed), with the
    cardiac ``phase`` of every frame when given; raises what the fit raises."""
    name, config = _method_and_config(key)
    return fit_method(
        name, frames, reference=ph.reference, contrast_frames=ph.contrast_frames,
        mask=ph.reference_mask, config=config, fov_mask=ph.fov_mask,
        **({} if phase is None else {"cardiac_phase": phase}),
    )


def _timed_fields(key: str, i: int, stressed: int, pred, score, ph, t: tuple, sig: dict
                  ) -> dict:
    """The columns of a calibration row from ``method`` on: the frame, its prediction's
    outcome and true MD, the times ``t = (t0, t1, t2)`` around predict and assess, and the
    signals ``sig``."""
    t0, t1, t2 = t
    return {
        "method": key,
        "preset": key.partition("/")[2],
        "frame": i,
        "stressed": stressed,
        "lost": int(pred.lost),
        "md_px": score.md,
        "spacing_mm": ph.pixel_spacing_mm,
        "predict_ms": 1e3 * (t1 - t0),
        "confidence_ms": 1e3 * (t2 - t1),
        "fallback_tier": pred.fallback,
        "library_frame": int(pred.library_frame),
        **sig,
    }


def collect(
    seed: int,
    realistic: bool,
    n_frames: int,
    n_contrast: int,
    methods: tuple[str, ...] = METHOD_KEYS,
    frame_step: int = 1,
    severities: tuple[float, ...] = SEVERITIES,
    heart_rate_bpm: float | None = None,
) -> list[dict]:
    """Rows (one per live frame, variant and method) of one phantom case.

    Every failure case of :data:`STRESS_KINDS` is run at each of ``severities``.

    ``frame_step`` keeps every so many live frames as rows. Every live frame is predicted,
    in order: with ``lk_live_warm_start`` (the robust preset) a frame's prediction starts
    from the previous frame's tracks. A method that refuses a variant
    (``UnsupportedMethodError``: CRD without a diaphragm) gives no rows for it.
    ``heart_rate_bpm``: beating phantoms (``make_phantom(heart_rate_bpm=)``); the gated
    method is given their cardiac phase.
    """
    ph = make_phantom(
        seed=seed,
        realistic=realistic,
        n_frames=n_frames,
        n_contrast=n_contrast,
        heart_rate_bpm=heart_rate_bpm,
    )
    phase = ph.cardiac_phase if heart_rate_bpm is not None else None
    live = [i for i in range(ph.frames.shape[0]) if i not in ph.contrast_frames]
    rows = []
    variants = [("clean", 0.0)] + [(k, sev) for k in STRESS_KINDS for sev in severities]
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
        kept = set(live[::frame_step])
        lines = {i: centerline(masks[i]) for i in kept}
        for key in methods:
            name = key.partition("/")[0]
            try:
                comp = fit_case(key, ph, frames, phase)
            except UnsupportedMethodError:
                continue
            assessor = ConfidenceAssessor(  # signals only
                comp, name, calibrations={}, reference_frame=frames[ph.reference]
            )
            for i in live:
                t0 = time.perf_counter()
                if phase is not None and getattr(comp, "uses_cardiac_phase", False):
                    pred = comp.predict(frames[i], phase=float(phase[i]))
                else:
                    pred = comp.predict(frames[i])
                t1 = time.perf_counter()
                if i not in kept:  # predicted for the warm start, not scored
                    continue
                sig = assessor.signals(pred, frames[i])
                t2 = time.perf_counter()
                score = score_frame(
                    masks[i], pred.mask, pixel_spacing_mm=None, true_centerline=lines[i]
                )
                beat = "" if heart_rate_bpm is None else f"-beat{heart_rate_bpm:g}"
                rows.append(
                    {
                        "case": f"{'real' if realistic else 'syn'}-{seed}{beat}",
                        "seed": seed,
                        "realistic": int(realistic),
                        "kind": kind,
                        "severity": severity,
                        **_timed_fields(key, i, int(stressed[i]), pred, score, ph,
                                        (t0, t1, t2), sig),
                    }
                )
    return rows


#: The methods whose fallback tiers have a calibration of their own (the paper's preset
#: keeps every fallback frame flagged, its outputs unchanged).
FALLBACK_METHODS = ("mrc/robust", "gated")


def _lost_tracks(tracker, frame8, points, previous=None) -> TrackResult:
    """A live tracking that lost every point (the gated method's tiers, forced)."""
    pts = np.asarray(points, np.float32)
    return TrackResult(pts.copy(), np.zeros_like(pts), np.zeros(len(pts), bool))


def collect_tracks_lost(
    seed: int,
    realistic: bool,
    n_frames: int,
    n_contrast: int,
    methods: tuple[str, ...] = FALLBACK_METHODS,
    frame_step: int = 1,
    heart_rate_bpm: float | None = None,
) -> list[dict]:
    """Rows of one phantom case with every live track taken away (``kind`` "tracks_lost").

    The method is fitted on the clean run; each kept live frame is then predicted as if
    its tracking had lost every non-vascular corner: MRC through
    ``Compensator.predict_from_flow`` with nothing tracked (its fallback tiers: with the
    robust preset, one global motion by the phase correlation of the frame), the gated
    method with its live tracking replaced by one that tracks nothing (its image tier:
    the most alike library roadmap, unmoved; the cardiac phase is not given). The images
    are the clean ones: what the rows measure is what a tier cannot see, not the noise.
    """
    ph = make_phantom(
        seed=seed,
        realistic=realistic,
        n_frames=n_frames,
        n_contrast=n_contrast,
        heart_rate_bpm=heart_rate_bpm,
    )
    live = [i for i in range(ph.frames.shape[0]) if i not in ph.contrast_frames]
    kept = live[::frame_step]
    lines = {i: centerline(ph.true_masks[i]) for i in kept}
    rows = []
    for key in methods:
        if key not in FALLBACK_METHODS:
            continue
        name = key.partition("/")[0]
        comp = fit_case(key, ph, ph.frames)
        assessor = ConfidenceAssessor(
            comp, name, calibrations={}, reference_frame=ph.frames[ph.reference]
        )
        for i in kept:
            t0 = time.perf_counter()
            if name == "gated":
                with mock.patch.object(gated_engine, "track_live", _lost_tracks):
                    pred = comp.predict(ph.frames[i])
            else:
                n = len(comp.nonvascular_corners)
                frame8 = check_live_frame(ph.frames[i], comp.reference_mask.shape, comp.window)
                pred = comp.predict_from_flow(
                    np.zeros((n, 2), np.float32), np.zeros(n, bool), frame8=frame8
                )
            t1 = time.perf_counter()
            sig = assessor.signals(pred, ph.frames[i])
            t2 = time.perf_counter()
            score = score_frame(
                ph.true_masks[i], pred.mask, pixel_spacing_mm=None, true_centerline=lines[i]
            )
            beat = "" if heart_rate_bpm is None else f"-beat{heart_rate_bpm:g}"
            rows.append(
                {
                    "case": f"{'real' if realistic else 'syn'}-{seed}{beat}",
                    "seed": seed,
                    "realistic": int(realistic),
                    "kind": "tracks_lost",
                    "severity": 1.0,
                    **_timed_fields(key, i, 1, pred, score, ph, (t0, t1, t2), sig),
                }
            )
    return rows


def read_rows(path: Path) -> list[dict]:
    """Rows of a ``--frames-csv`` file, numbers parsed.

    Rows of files written before the baselines were calibrated have no ``method`` (it is
    ``mrc/<preset>``); a signal they lack, or an empty cell, is NaN.
    """
    ints = ("seed", "realistic", "frame", "stressed", "lost")
    opener = gzip.open if path.suffix == ".gz" else open
    with opener(path, "rt", newline="", encoding="utf-8") as fh:
        rows = list(csv.DictReader(fh))
    for r in rows:
        for k, v in r.items():
            if k in ints:
                r[k] = int(v)
            elif k not in ("case", "kind", "preset", "split", "method", "fallback_tier"):
                r[k] = float(v) if v != "" else float("nan")
        if not r.get("method"):
            r["method"] = f"mrc/{r['preset']}"
        for sig in SIGNALS:
            r.setdefault(sig, float("nan"))
    return rows


def drawn_by_mrc(row: dict) -> bool:
    """Whether a gated row's roadmap is its MRC's own prediction (``library_frame`` -1, no
    tier; :meth:`mrc.confidence.ConfidenceAssessor.drawn_by_mrc`): such a frame is judged
    with MRC's calibration, so the ``gated`` fit leaves it out. Rows written without
    ``library_frame`` tell it by their ``library_correction_px``, undefined exactly there."""
    if row["method"] != "gated" or row.get("fallback_tier", "") or row.get("fallback") == 1.0:
        return False
    j = row.get("library_frame", float("nan"))
    if j == "" or not np.isfinite(float(j)):
        return not np.isfinite(row.get("library_correction_px", np.nan))
    return int(j) == -1


def fit_rows(rows: list[dict]) -> list[dict]:
    """The rows a calibration is fitted and scored on: not lost, with a finite MD, and not
    a gated frame its MRC drew (:func:`drawn_by_mrc`: judged with MRC's calibration, so the
    ``gated`` calibration is fitted on the library's roadmaps only)."""
    return [r for r in rows if not r["lost"] and np.isfinite(r["md_px"]) and not drawn_by_mrc(r)]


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


def calibrate(
    key: str, train: list[dict], held: list[dict], args, signals: tuple[str, ...] = SIGNALS
) -> Calibration:
    """Fit one method's coefficients on ``train`` (``args.quantile``), score on ``held``.

    Only ``signals`` take part (the others get 0), and of those only the ones defined on
    some training frame (a column of zeros would leave its coefficient arbitrary).
    """
    used = [j for j, s in enumerate(SIGNALS) if s in signals]
    x_all = design(train)
    used = [j for j in used if np.any(x_all[:, j] != 0)]
    x = np.c_[np.ones(len(train)), x_all[:, used]]
    y = np.array([r["md_px"] for r in train])
    fit = nnls(x, y)[0] if args.quantile is None else quantile_fit(x, y, args.quantile)
    coef = np.zeros(len(SIGNALS) + 1)
    coef[0] = fit[0]
    coef[1 + np.array(used, int)] = fit[1:]
    steps = [r.get("frame_step", float("nan")) for r in train]
    train_sev = sorted({float(r["severity"]) for r in train if r["kind"] != "clean"})
    held_sev = sorted({float(r["severity"]) for r in held if r["kind"] != "clean"})
    bpm = getattr(args, "heart_rate_bpm", None)
    flow = getattr(args, "library_flow", DEFAULT_LIBRARY_FLOW)
    flow = flow if key.startswith("gated") else DEFAULT_LIBRARY_FLOW
    step = int(np.nanmax(steps)) if np.isfinite(steps).any() else 1
    cal = Calibration(
        method=key,
        intercept_px=float(coef[0]),
        coefficients={s: float(c) for s, c in zip(SIGNALS, coef[1:], strict=True)},
    )
    expected = cal.intercept_px + design(held) @ cal.vector()
    heldout = scores(held, expected, args.threshold_mm)
    for kind in ("clean", *STRESS_KINDS):
        sel = [j for j, r in enumerate(held) if r["kind"] == kind]
        if not sel:
            continue
        heldout[f"kind_{kind}"] = scores([held[j] for j in sel], expected[sel], args.threshold_mm)
    heldout["median_confidence_ms"] = round(float(np.median([r["confidence_ms"] for r in held])), 3)
    heldout["median_predict_ms"] = round(float(np.median([r["predict_ms"] for r in held])), 3)
    source = (
        f"benchmarks/calibrate_confidence.py --train-seeds {args.train_seeds} "
        f"--heldout-seeds {args.heldout_seeds} --train-realistic {args.train_realistic} "
        f"--heldout-realistic {args.heldout_realistic} --frames {args.frames} "
        f"--contrast {args.contrast} --quantile {args.quantile or 'mean'}"
        f"{f' --frame-step {step}' if step > 1 else ''}"
        f"{f' --heart-rate-bpm {bpm:g}' if bpm else ''}"
        f"{f' --library-flow {flow}' if flow != DEFAULT_LIBRARY_FLOW else ''}; "
        f"method {key} (signals {', '.join(SIGNALS[j] for j in used)}); "
        "variants clean and "
        f"{', '.join(STRESS_KINDS)} at severities {_sev(train_sev)} (training), "
        f"{_sev(held_sev)} (held out); {len(train)} training and "
        f"{len(held)} held-out frames (held-out: other seeds); "
        f"{dt.datetime.now(dt.UTC):%Y-%m-%d}"
    )
    raw = np.array([[r[s] for s in SIGNALS] for r in train], np.float64)
    finite = np.isfinite(raw).any(axis=0)
    # Only the signals the fit weighs (beyond their range it extrapolates; the others are
    # then not computed at all); ``fallback`` is a flag, a fallback frame is flagged anyway.
    top = {
        s: float(np.nanmax(raw[:, j]))
        for j, s in enumerate(SIGNALS)
        if finite[j] and s != "fallback" and cal.coefficients.get(s, 0.0) > 0
    }
    expected_beyond = np.array(
        [any(np.isfinite(r[s]) and r[s] > top[s] for s in top) for r in held], bool
    )
    md_mm = np.array([r["md_px"] * r["spacing_mm"] for r in held])
    heldout["beyond_range_share"] = round(float(expected_beyond.mean()), 4) if held else None
    heldout["beyond_range_share_md_lt_0.3mm"] = (
        round(float(expected_beyond[md_mm < 0.3].mean()), 4) if (md_mm < 0.3).any() else None
    )
    return Calibration(cal.method, cal.intercept_px, cal.coefficients, heldout, source, top)


#: What a fallback tier's expected error weighs: how far its roadmap lies from the nearest
#: contrasted frame's, and how far the live motion lies from that frame's.
FALLBACK_FIT_SIGNALS: tuple[str, ...] = ("fallback_residual_px", "fallback_state_gap_px")


def calibrate_fallback(key: str, train: list[dict], held: list[dict], args) -> Calibration:
    """The ``"<key>/fallback"`` calibration: fitted on the training rows whose roadmap came
    through a fallback tier (``--tracks-lost``), scored on the held-out ones."""
    cal = calibrate(key + FALLBACK_SUFFIX, train, held, args, FALLBACK_FIT_SIGNALS)

    def cases(rows: list[dict]) -> str:
        return ", ".join(sorted({r["case"] for r in rows}))

    used = [s for s in FALLBACK_FIT_SIGNALS if cal.coefficients.get(s, 0.0) > 0]
    source = (
        f"benchmarks/calibrate_confidence.py --fit-fallback {key} --quantile "
        f"{args.quantile or 'mean'}; the frames of {key}'s fallback tiers with every live "
        f"track taken away (--tracks-lost), training {cases(train)} ({len(train)} frames), "
        f"held out {cases(held)} ({len(held)} frames); signals "
        f"{', '.join(used) or 'none'}; {dt.datetime.now(dt.UTC):%Y-%m-%d}"
    )
    return Calibration(
        cal.method, cal.intercept_px, cal.coefficients, cal.heldout, source, cal.signal_max
    )


def _sev(values: list[float]) -> str:
    return ", ".join(f"{v:g}" for v in values) or "none"


#: The signals each calibration weighs (others get 0; the baselines: all they have). Both
#: MRC presets weigh the seven original signals and ``tissue_gap_px``, which lifts the
#: paper preset's held-out AUROC at severity 1 from 0.74 to 0.95 and, with the robust
#: preset's contrast-blind vessel tracks, flags its frames over 1 mm (docs/CONFIDENCE.md).
FIT_SIGNALS: dict[str, tuple[str, ...]] = {
    "mrc/paper": (*SIGNALS[:7], "tissue_gap_px"),
    "mrc/robust": (*SIGNALS[:7], "tissue_gap_px"),
    # An affine's quadratic-field residual is rounding noise (1e-7 px), not a signal.
    "wssd": tuple(s for s in SIGNALS if s != "field_residual_px"),
    "crd": tuple(s for s in SIGNALS if s != "field_residual_px"),
    # The gated method: MRC's tracks (no pair spread: it combines no pairs) and how far the
    # library roadmap had to be moved; not the still corners (read by the advice only).
    "gated": tuple(s for s in SIGNALS if s not in ("spread_px", "still_motion_px")),
}


def _severities(text: str) -> tuple[float, ...]:
    try:
        values = tuple(float(t) for t in text.split(",") if t.strip())
    except ValueError:
        raise argparse.ArgumentTypeError(
            f"--train-severities: expected comma-separated numbers (e.g. 1,2,3), got {text!r}"
        ) from None
    if not values or min(values) <= 0:
        raise argparse.ArgumentTypeError(
            f"--train-severities: expected at least one severity above 0, got {text!r}"
        )
    return values


def _keys(text: str) -> tuple[str, ...]:
    keys = tuple(k for k in text.split(",") if k)
    bad = [k for k in keys if k not in METHOD_KEYS]
    if bad:
        raise SystemExit(f"--methods/--fit: unknown {bad}; expected from {METHOD_KEYS}")
    return keys


def _write_csv(path: Path, rows: list[dict]) -> None:
    """All rows (the union of their columns, empty where a row lacks one), atomically."""
    fields = list(dict.fromkeys(k for r in rows for k in r))
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=path.parent, suffix=".partial")
    try:
        with os.fdopen(fd, "wb") as raw:
            # mtime=0: the same rows give the same bytes (gzip.open takes no mtime).
            binary = gzip.GzipFile(fileobj=raw, mode="wb", mtime=0) if path.suffix == ".gz" else raw
            with io.TextIOWrapper(binary, encoding="utf-8", newline="") as fh:
                w = csv.DictWriter(fh, fieldnames=fields, restval="")
                w.writeheader()
                w.writerows(rows)
        os.replace(tmp, path)
    finally:
        if os.path.exists(tmp):
            os.remove(tmp)


def _collect_case(args, part: str, seed: int, realistic: bool) -> list[dict]:
    """The rows of one phantom case of ``part`` as ``args`` ask (the fallback tiers' rows
    with ``--tracks-lost``)."""
    case = (seed, realistic, args.frames, args.contrast, args.methods, args.frame_step)
    if args.tracks_lost:
        return collect_tracks_lost(*case, args.heart_rate_bpm)
    severities = args.train_severities if part == "train" else SEVERITIES
    return collect(*case, severities, args.heart_rate_bpm)


def add_library_flow_arg(ap: argparse.ArgumentParser) -> None:
    """``--library-flow``, shared with ``bench_alarm.py``."""
    ap.add_argument(
        "--library-flow", choices=LIBRARY_FLOWS, default=DEFAULT_LIBRARY_FLOW,
        help="where the gated method's library roadmaps come from (GatingConfig."
        f"library_flow; default {DEFAULT_LIBRARY_FLOW!r}, the GatingConfig default)",
    )


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--train-seeds", default="0-5", help="synthetic training seeds")
    ap.add_argument("--heldout-seeds", default="6-9", help="synthetic held-out seeds")
    ap.add_argument("--train-realistic", default="0-2")
    ap.add_argument("--heldout-realistic", default="3-4")
    ap.add_argument("--frames", type=int, default=60)
    ap.add_argument("--contrast", type=int, default=14)
    ap.add_argument("--threshold-mm", type=float, default=1.0)
    ap.add_argument(
        "--heart-rate-bpm",
        type=float,
        default=None,
        help="beating phantoms at this heart rate (the gated method's calibration: 70)",
    )
    add_library_flow_arg(ap)
    ap.add_argument(
        "--train-severities",
        type=_severities,
        default=TRAIN_SEVERITIES,
        help="failure-case severities of the training seeds (comma-separated; default "
        f"{_sev(list(TRAIN_SEVERITIES))}; the held-out seeds run {_sev(list(SEVERITIES))})",
    )
    ap.add_argument("--out", type=Path, required=True, help="confidence.json to write")
    ap.add_argument("--frames-csv", type=Path, help="per-frame signals and truth (CSV)")
    ap.add_argument(
        "--from-csv",
        type=Path,
        action="append",
        default=[],
        help="rows of an earlier --frames-csv (repeatable; a later file's rows replace an "
        "earlier one's of the same method and split); with --methods, only the methods not "
        "collected anew are kept from them",
    )
    ap.add_argument(
        "--methods",
        type=_keys,
        default=None,
        help=f"calibration keys to run on the phantoms (default: all of {','.join(METHOD_KEYS)}"
        " without --from-csv, none with it)",
    )
    ap.add_argument("--parts", default="train,heldout", help="which splits to run")
    ap.add_argument(
        "--tracks-lost",
        action="store_true",
        help="collect the fallback tiers' rows instead: every live track taken away "
        f"(methods {', '.join(FALLBACK_METHODS)})",
    )
    ap.add_argument(
        "--fit-fallback",
        type=_keys,
        default=(),
        help="fit the '<method>/fallback' calibrations of these methods from the rows of "
        "--fallback-csv and those collected with --tracks-lost",
    )
    ap.add_argument(
        "--fallback-csv",
        type=Path,
        action="append",
        default=[],
        help="rows of an earlier --tracks-lost --frames-csv (repeatable)",
    )
    ap.add_argument(
        "--frame-step", type=int, default=1, help="keep every so many live frames (rows)"
    )
    ap.add_argument(
        "--fit",
        type=_keys,
        default=None,
        help="calibrations to fit (default: every method with rows); the other calibrations "
        "of --out are kept as they are; 'none' with --fit '' writes only the CSV",
    )
    ap.add_argument(
        "--quantile",
        type=lambda t: None if t == "mean" else float(t),
        default=0.8,
        help="fit this quantile of the error (default 0.8: a bound the error stays under "
        "4 frames in 5); 'mean' fits the mean (NNLS)",
    )
    args = ap.parse_args(argv)
    if args.methods is None:  # the gated method is calibrated on beating phantoms only
        default = METHOD_KEYS if args.heart_rate_bpm else METHOD_KEYS[:-1]
        args.methods = () if args.from_csv or args.fallback_csv else default
    args.collected = set(args.methods)

    def seeds(text: str) -> list[int]:
        a, _, b = text.partition("-")
        return list(range(int(a), int(b or a) + 1)) if text else []

    t0 = time.perf_counter()
    rows_by: dict[tuple[str, str], list[dict]] = {}
    for path in args.from_csv:
        got: dict[tuple[str, str], list[dict]] = {}
        for r in read_rows(path):
            if r["method"] not in args.collected:
                got.setdefault((r["method"], r["split"]), []).append(r)
        rows_by.update(got)
    parts = set(args.parts.split(","))
    for part, syn, real in (
        ("train", args.train_seeds, args.train_realistic),
        ("heldout", args.heldout_seeds, args.heldout_realistic),
    ):
        if not args.methods or part not in parts:
            continue
        for realistic, text in ((False, syn), (True, real)):
            for s in seeds(text):
                with library_flow(args.library_flow):
                    rows = _collect_case(args, part, s, realistic)
                for r in rows:
                    r["split"] = part
                    r["frame_step"] = args.frame_step
                    rows_by.setdefault((r["method"], part), []).append(r)
                print(
                    f"{part} {'real' if realistic else 'syn'}-{s}: {len(rows)} rows "
                    f"({time.perf_counter() - t0:.0f} s)",
                    flush=True,
                )

    def usable(rows: list[dict]) -> list[dict]:
        return [r for r in rows if not r["lost"] and np.isfinite(r["md_px"])]

    have = [k for k in METHOD_KEYS if (k, "train") in rows_by]
    fit = have if args.fit is None else [k for k in args.fit if k in have]
    old = {}
    if args.out.exists():
        old = {k: c for k, c in load_calibration(str(args.out)).items()}
    cals = dict(old)
    fit = [] if args.tracks_lost else fit  # those rows are for the fallback fit only
    for key in fit:
        tr = fit_rows(rows_by.get((key, "train"), []))
        te = fit_rows(rows_by.get((key, "heldout"), []))
        cals[key] = calibrate(key, tr, te, args, FIT_SIGNALS.get(key, SIGNALS))
    tiers = [r for path in args.fallback_csv for r in read_rows(path)]
    if args.tracks_lost:
        tiers += [r for rows in rows_by.values() for r in rows]
    tiers = [r for r in usable(tiers) if r.get("fallback") == 1.0]
    for key in args.fit_fallback:
        tr = [r for r in tiers if r["method"] == key and r["split"] == "train"]
        te = [r for r in tiers if r["method"] == key and r["split"] == "heldout"]
        if not tr:
            raise SystemExit(f"--fit-fallback {key}: no fallback-tier training rows")
        cals[key + FALLBACK_SUFFIX] = calibrate_fallback(key, tr, te, args)
        fit.append(key + FALLBACK_SUFFIX)
    order = [k for m in METHOD_KEYS for k in (m, m + FALLBACK_SUFFIX) if k in cals]
    order += [k for k in cals if k not in order]
    doc = {
        "format": "mrc-confidence",
        "version": 1,
        "calibrations": [cals[k].to_dict() for k in order],
    }
    if fit:
        args.out.parent.mkdir(parents=True, exist_ok=True)
        fd, tmp = tempfile.mkstemp(dir=args.out.parent, suffix=".partial")
        with os.fdopen(fd, "w", encoding="utf-8") as fh:
            json.dump(doc, fh, indent=2)
            fh.write("\n")
        os.replace(tmp, args.out)
    if args.frames_csv:
        allrows = [
            r
            for key in METHOD_KEYS
            for part in ("train", "heldout")
            for r in rows_by.get((key, part), [])
        ]
        _write_csv(args.frames_csv, allrows)
    for key in fit:
        h = cals[key].heldout
        print(
            f"{key}: held-out {h['frames']} frames, AUROC {h['auroc_md_gt_0.5mm']}, "
            f"Spearman {h['spearman']}, >1 mm flagged {h['flagged_share_md_gt_1mm']}, "
            f"<0.3 mm flagged {h['flagged_share_md_lt_0.3mm']}"
        )
    print(f"wall {time.perf_counter() - t0:.0f} s", file=sys.stderr)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

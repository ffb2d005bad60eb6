"""Speed and memory of the MRC engine, measured side by side with bare LK tracking.

Run on demand (not part of the tests)::

    .venv/bin/python benchmarks/bench_engine.py            # 512 and 1024, paper preset
    .venv/bin/python benchmarks/bench_engine.py --sizes 512 --preset robust
    # the default preset beside itself without the live warm start
    .venv/bin/python benchmarks/bench_engine.py --preset robust --set lk_live_warm_start=False

For each frame size it builds the realistic phantom (real hepatic tree), fits MRC on the
contrasted frames with about
300 vascular and 500 non-vascular corners, then for every live frame times

* the bare Lucas-Kanade tracking of the non-vascular corners (one direct
  ``cv2.calcOpticalFlowPyrLK`` call with the same parameters: the floor), and
* ``Compensator.predict`` (tracking + prediction + GOF + mask mapping), per stage, for the
  preset and for a variant of it (``--set``; by default with warm-started live tracking,
  ``lk_live_warm_start``),

interleaved frame by frame so all see the same machine state, and reports medians and
their ratios. With a forward-backward check (``--preset robust``) the bare floor is two
LK passes (forward, then back to the reference), as the preset needs. It also reports the
learning time (tracking the contrasted frames and fitting) beside two floors (the bare LK of
every corner through the other contrasted frames from scratch, and the same started at the
reference positions on the base image only, as the warm-started preset mostly tracks), and
the peak memory of the prediction loop as the number of frames grows. With
``vascular_track_contrast_px`` (the robust preset) a third floor is the warm-started bare
LK of exactly the tracks the preset learns from: the vascular corners on the
local-contrast copies of the frames, the non-vascular ones on the frames. One more fit,
not timed, counts the learning's LK calls and where its time goes (corners, the
forward-backward probe, the local-contrast copies, warm and cold LK calls, the fit).
"""

from __future__ import annotations

import argparse
import ast
import gc
import json
import platform
import statistics
import time
import tracemalloc

import cv2
import numpy as np

import mrc.engine.compensator as compensator_module
from mrc import Compensator, MRCConfig
from mrc.engine.tracking import lk_parameters
from mrc.engine.window import local_contrast_frames
from mrc.phantom import make_phantom


def _median(xs: list[float]) -> float:
    return float(statistics.median(xs))


def _overrides(pairs: list[str]) -> dict[str, object]:
    """``field=value`` strings as MRCConfig changes (values parsed as Python literals)."""
    out: dict[str, object] = {}
    for pair in pairs:
        key, sep, val = pair.partition("=")
        if not sep:
            raise SystemExit(f"--set {pair!r}: expected field=value")
        try:
            out[key] = ast.literal_eval(val)
        except (ValueError, SyntaxError):
            out[key] = val
    return out


def _warm_floor_ms(
    pairs: list[tuple[np.ndarray, np.ndarray, np.ndarray]], r_index: int, lk: dict, passes: int
) -> float:
    """Bare LK of each ``(reference8, frames8, points)`` through every other frame, started
    at the reference positions on the base image only, milliseconds."""
    warm_lk = {**lk, "maxLevel": 0, "flags": cv2.OPTFLOW_USE_INITIAL_FLOW}
    t0 = time.perf_counter()
    for ref8, frames8, pts in pairs:
        for m in range(len(frames8)):
            if m == r_index:
                continue
            nxt, _, _ = cv2.calcOpticalFlowPyrLK(ref8, frames8[m], pts, pts.copy(), **warm_lk)
            if passes == 2:
                cv2.calcOpticalFlowPyrLK(frames8[m], ref8, nxt, pts.copy(), **warm_lk)
    return (time.perf_counter() - t0) * 1e3


def _learning_profile(contrast: np.ndarray, r_index: int, mask: np.ndarray, cfg) -> dict:
    """One untimed fit with its LK calls counted and its stages timed, milliseconds.

    LK calls are "warm" (started from given positions, ``OPTFLOW_USE_INITIAL_FLOW``) or
    "cold" (from scratch, the full pyramid: the retries of failed warm tracks in a
    warm-started preset), each with its number of calls, points and time.
    """
    lk_calls: dict[str, list[float]] = {"warm": [0, 0, 0.0], "cold": [0, 0, 0.0]}
    stages: dict[str, float] = {}
    bare_lk = cv2.calcOpticalFlowPyrLK

    def counted_lk(prev, nxt, pts, guess, **kw):
        t0 = time.perf_counter()
        out = bare_lk(prev, nxt, pts, guess, **kw)
        row = lk_calls["warm" if kw.get("flags", 0) else "cold"]
        row[0], row[1], row[2] = row[0] + 1, row[1] + len(pts), row[2] + time.perf_counter() - t0
        return out

    def timed(name, fn):
        def call(*args, **kwargs):
            t0 = time.perf_counter()
            out = fn(*args, **kwargs)
            stages[name] = stages.get(name, 0.0) + (time.perf_counter() - t0) * 1e3
            return out

        return call

    names = ("detect_corners", "probe_fb_threshold", "local_contrast_frames", "_learn_model")
    saved = {name: getattr(compensator_module, name) for name in names}
    cv2.calcOpticalFlowPyrLK = counted_lk
    for name, fn in saved.items():
        setattr(compensator_module, name, timed(name, fn))
    try:
        comp = Compensator.fit(contrast, r_index, mask, cfg)
    finally:
        cv2.calcOpticalFlowPyrLK = bare_lk
        for name, fn in saved.items():
            setattr(compensator_module, name, fn)
    return {
        "learning_ms": comp.learning_time_s * 1e3,
        "stages_ms": stages,
        "lk_calls": {k: int(v[0]) for k, v in lk_calls.items()},
        "lk_points": {k: int(v[1]) for k, v in lk_calls.items()},
        "lk_ms": {k: v[2] * 1e3 for k, v in lk_calls.items()},
    }


def bench_size(
    size: int, preset: str, repeats: int, n_frames: int, variant: dict[str, object] | None = None
) -> dict:
    ph = make_phantom(seed=0, size=size, n_frames=n_frames, n_contrast=14, realistic=True)
    scale = size // 512
    cfg = MRCConfig.preset(preset).replace(
        max_vascular_corners=300,
        max_nonvascular_corners=500,
        quality_level=0.001,
        min_distance=5.0 * scale,
        warp_sigma_px=24.0 * scale,
        warp_grid_step=8 * scale,
    )
    contrast = ph.frames[list(ph.contrast_frames)]
    lk = lk_parameters(cfg)
    passes = 1 if cfg.fb_max_error is None else 2  # the forward-backward check tracks back
    r_index = ph.contrast_frames.index(ph.reference)
    learn, learn_floor, learn_warm_floor, learn_split_floor = [], [], [], []
    contrast_px = cfg.vascular_track_contrast_px
    for _ in range(repeats):
        comp = Compensator.fit(contrast, r_index, ph.reference_mask, cfg)
        learn.append((comp.training.track_s, comp.training.fit_s))
        # The learning's floor: every corner through every other contrasted frame by bare
        # from-scratch LK, with as many passes as the preset needs (no fit, no corners).
        frames8 = comp.window.apply(contrast)
        every = np.concatenate([comp.vascular_corners, comp.nonvascular_corners]).reshape(-1, 1, 2)
        t0 = time.perf_counter()
        for m in range(len(contrast)):
            if m == r_index:
                continue
            nxt, _, _ = cv2.calcOpticalFlowPyrLK(
                comp.reference_frame, frames8[m], every, None, **lk
            )
            if passes == 2:
                cv2.calcOpticalFlowPyrLK(frames8[m], comp.reference_frame, nxt, None, **lk)
        learn_floor.append((time.perf_counter() - t0) * 1e3)
        # The warm floor: the same bare calls started at the reference positions on the
        # base image only (maxLevel 0), as a warm-started preset's tracks mostly are.
        learn_warm_floor.append(
            _warm_floor_ms([(comp.reference_frame, frames8, every)], r_index, lk, passes)
        )
        if contrast_px is not None:
            # The split floor: the tracks the preset learns from, the vascular corners on
            # the local-contrast copies (made beforehand, not timed here).
            contrast8 = local_contrast_frames(frames8, float(contrast_px))
            nv = len(comp.vascular_corners)
            learn_split_floor.append(
                _warm_floor_ms(
                    [
                        (contrast8[r_index], contrast8, every[:nv].copy()),
                        (comp.reference_frame, frames8, every[nv:].copy()),
                    ],
                    r_index,
                    lk,
                    passes,
                )
            )
    profile = _learning_profile(contrast, r_index, ph.reference_mask, cfg)
    pts = comp.nonvascular_corners.reshape(-1, 1, 2)
    ref = comp.reference_frame
    # The variant (by default the preset with warm-started live tracking,
    # lk_live_warm_start), predicted on the same frames in the same loop.
    changes = {"lk_live_warm_start": True} if variant is None else variant
    warm = Compensator.fit(
        contrast,
        ph.contrast_frames.index(ph.reference),
        ph.reference_mask,
        cfg.replace(**changes),
    )
    warm_learn = []
    for _ in range(repeats):
        other = Compensator.fit(
            contrast,
            ph.contrast_frames.index(ph.reference),
            ph.reference_mask,
            cfg.replace(**changes),
        )
        warm_learn.append((other.training.track_s, other.training.fit_s))
    live = [i for i in range(ph.frames.shape[0]) if i not in ph.contrast_frames]
    bare, pyramid = [], []
    total = {"cold": [], "warm": []}
    stages = {v: {"track_ms": [], "predict_ms": [], "gof_ms": [], "warp_ms": []} for v in total}
    for _ in range(repeats):
        comp.reset_live_tracking()  # each repeat starts cold, as a run does
        warm.reset_live_tracking()
        for i in live:
            frame = ph.frames[i]
            t0 = time.perf_counter()
            nxt, _, _ = cv2.calcOpticalFlowPyrLK(ref, frame, pts, None, **lk)
            if passes == 2:
                cv2.calcOpticalFlowPyrLK(frame, ref, nxt, None, **lk)
            bare.append((time.perf_counter() - t0) * 1e3)
            # What reusing a prebuilt reference pyramid would save (OpenCV's Python binding
            # cannot pass one to calcOpticalFlowPyrLK).
            t0 = time.perf_counter()
            cv2.buildOpticalFlowPyramid(ref, lk["winSize"], lk["maxLevel"], withDerivatives=True)
            pyramid.append((time.perf_counter() - t0) * 1e3)
            for variant, method in (("cold", comp), ("warm", warm)):
                t0 = time.perf_counter()
                pred = method.predict(frame)
                total[variant].append((time.perf_counter() - t0) * 1e3)
                for k, values in stages[variant].items():
                    values.append(getattr(pred.timings, k))

    # Memory of the prediction loop keeping every roadmap (what a run holds), by frame count.
    memory = {}
    for n in (len(live) // 2, len(live)):
        gc.collect()
        tracemalloc.start()
        kept = [comp.predict(ph.frames[i]).mask for i in live[:n]]
        _, peak = tracemalloc.get_traced_memory()
        tracemalloc.stop()
        memory[n] = peak / 2**20
        del kept
    return {
        "size": size,
        "preset": preset,
        "n_vascular": len(comp.vascular_corners),
        "n_nonvascular": len(comp.nonvascular_corners),
        "n_pairs": comp.model.n_pairs,
        "lk_passes": passes,
        "bare_lk_ms": _median(bare),
        "reference_pyramid_ms": _median(pyramid),
        "predict_total_ms": _median(total["cold"]),
        "ratio_total_over_lk": _median(total["cold"]) / _median(bare),
        "stages_ms": {k: _median(v) for k, v in stages["cold"].items()},
        "warm_predict_total_ms": _median(total["warm"]),
        "warm_ratio_total_over_lk": _median(total["warm"]) / _median(bare),
        "warm_stages_ms": {k: _median(v) for k, v in stages["warm"].items()},
        "variant": {k: repr(v) for k, v in changes.items()},
        "learning_ms": _median([(a + b) * 1e3 for a, b in learn]),
        "learning_bare_lk_ms": _median(learn_floor),
        "learning_warm_lk_ms": _median(learn_warm_floor),
        # Each fit over the floor measured right after it: steadier than the ratio of the
        # medians on a machine whose load changes between repeats.
        "learning_over_warm_lk": _median(
            [(a + b) * 1e3 / f for (a, b), f in zip(learn, learn_warm_floor, strict=True)]
        ),
        "learning_split_lk_ms": _median(learn_split_floor) if learn_split_floor else None,
        "learning_profile": profile,
        "warm_learning_ms": _median([(a + b) * 1e3 for a, b in warm_learn]),
        "warm_fit_ms": _median([b * 1e3 for _, b in warm_learn]),
        "fit_ms": _median([b * 1e3 for _, b in learn]),
        "k_contrast": len(ph.contrast_frames),
        "peak_mib_by_frames": memory,
    }


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--sizes", type=int, nargs="+", default=[512, 1024])
    ap.add_argument("--preset", default="paper")
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--frames", type=int, default=60)
    ap.add_argument("--json", default=None, help="also write the results here")
    ap.add_argument(
        "--set",
        action="append",
        default=[],
        metavar="FIELD=VALUE",
        help="the variant timed beside the preset: these MRCConfig changes "
        "(default: lk_live_warm_start=True)",
    )
    args = ap.parse_args()
    variant = _overrides(args.set) if args.set else None
    print(f"# {platform.processor() or platform.machine()}, {cv2.getNumThreads()} OpenCV threads")
    results = [
        bench_size(s, args.preset, args.repeats, args.frames, variant) for s in args.sizes
    ]
    for r in results:
        print(
            f"{r['size']}x{r['size']} {r['preset']}: Nv={r['n_vascular']} "
            f"Nn={r['n_nonvascular']} pairs={r['n_pairs']}\n"
            f"  bare LK from scratch ({r['lk_passes']} pass(es)) {r['bare_lk_ms']:.2f} ms; "
            f"building the reference pyramid {r['reference_pyramid_ms']:.2f} ms"
        )
        changed = ", ".join(f"{k}={v}" for k, v in r["variant"].items())
        for label, key in (("predict", ""), (f"predict, {changed}", "warm_")):
            st = r[f"{key}stages_ms"]
            print(
                f"  {label} {r[f'{key}predict_total_ms']:.2f} ms "
                f"(x{r[f'{key}ratio_total_over_lk']:.2f} the bare LK) "
                f"= track {st['track_ms']:.2f} + predict {st['predict_ms']:.2f} "
                f"+ GOF {st['gof_ms']:.2f} + warp {st['warp_ms']:.2f}"
            )
        print(
            f"  learning {r['learning_ms']:.1f} ms "
            f"(x{r['learning_ms'] / r['learning_bare_lk_ms']:.2f} the bare LK of every corner "
            f"through the other contrasted frames, {r['learning_bare_lk_ms']:.1f} ms; "
            f"the same warm-started on the base image {r['learning_warm_lk_ms']:.1f} ms; "
            f"fit {r['fit_ms']:.2f} ms, k={r['k_contrast']}); with {changed}: "
            f"{r['warm_learning_ms']:.1f} ms (fit {r['warm_fit_ms']:.2f} ms)\n"
            f"  learning / the warm floor: x{r['learning_ms'] / r['learning_warm_lk_ms']:.2f} "
            f"(median of each fit's own ratio x{r['learning_over_warm_lk']:.2f})"
        )
        if r["learning_split_lk_ms"] is not None:
            print(
                f"  the warm floor of the tracks it learns from (vascular on the "
                f"local-contrast copies) {r['learning_split_lk_ms']:.1f} ms; learning "
                f"x{r['learning_ms'] / r['learning_split_lk_ms']:.2f} that"
            )
        prof = r["learning_profile"]
        calls = ", ".join(
            f"{k} {prof['lk_calls'][k]} calls / {prof['lk_points'][k]} points "
            f"{prof['lk_ms'][k]:.1f} ms"
            for k in ("warm", "cold")
        )
        stages = ", ".join(f"{k} {v:.1f} ms" for k, v in prof["stages_ms"].items())
        print(
            f"  one more fit, profiled: learning {prof['learning_ms']:.1f} ms; LK {calls}; "
            f"{stages}\n"
            f"  peak MiB by live frames kept {r['peak_mib_by_frames']}"
        )
    if len(results) > 1:
        for key in ("", "warm_"):
            ratio = results[1][f"{key}predict_total_ms"] / results[0][f"{key}predict_total_ms"]
            print(f"1024/512 {key or 'cold_'}predict time ratio: {ratio:.2f}")
            warp = (results[1][f"{key}stages_ms"]["warp_ms"]
                    / results[0][f"{key}stages_ms"]["warp_ms"])
            print(f"1024/512 {key or 'cold_'}mask mapping time ratio: {warp:.2f}")
    if args.json:
        with open(args.json, "w") as fh:
            json.dump(results, fh, indent=2)


if __name__ == "__main__":
    main()

"""How real do the phantoms look? Image statistics of the real runs next to each phantom mode.

Measures, the same way on a real run and on each phantom mode (``mrc.phantom.measure_realism``):
noise standard deviation, vessel-to-background contrast (mean, relative, peak, and by vessel
half-width) and the distribution of the Sato vesselness on and off the arteries; prints a
Markdown table. The real reference is the right-coronary run of the shared data
(``HasFragmentSequence.dcm``: frames 0-12 before contrast, frame 50 filled); the second run
(``XA-MONO2-8-12x-catheter.dcm``, faint vessels in every frame) gives a second noise level.
The real-background phantoms use frames 0-12 of the coronary run as their background.

Reads /work/shared/data (run on demand; not part of the test suite). With ``--preview PATH``
it also writes the side-by-side picture (real frames above, real-background phantom below).

Usage: ``python benchmarks/bench_phantom_realism.py [--data DIR] [--seed 0]
[--preview docs/images/phantom-real-background.png]``
"""

from __future__ import annotations

import argparse
import math
import pathlib
import time

import cv2
import numpy as np

from mrc.fov import detect_field_of_view
from mrc.io import load_sequence
from mrc.phantom import (
    HALFWIDTH_BINS,
    Realism,
    make_phantom,
    measure_realism,
    noise_std,
    unshadowed_fov,
)

RCA = "xa-rca-fodicom/HasFragmentSequence.dcm"
XA12 = "xa/XA-MONO2-8-12x-catheter.dcm"
BEFORE = slice(0, 13)  # before-contrast frames of the RCA run
FILLED = 50            # a frame with the right coronary artery filled


def rca_background_fov(frames: np.ndarray) -> np.ndarray:
    """Unshadowed field of view of the RCA run's before-contrast frames.

    The exposure (``detect_field_of_view``) less a 16 px penumbra, less what is fixed to
    the tube there: the top penumbra at the image edge (rows < 22), the semi-transparent
    leaf at the bottom (rows > 451), the wedge filter on the left (columns < 54) and two
    radiopaque markers (static over all 96 frames while the heart moves).
    """
    fov = unshadowed_fov(frames)
    fov[:22], fov[452:], fov[:, :54] = False, False, False
    yy, xx = np.mgrid[0:frames.shape[1], 0:frames.shape[2]]
    for x, y in ((326, 33), (473, 181)):
        fov &= np.hypot(xx - x, yy - y) > 7
    return fov


def phantom_modes(seed: int, background: np.ndarray, fov: np.ndarray):
    """(label, make_phantom kwargs) of the modes compared."""
    return [
        ("synthetic", {}),
        ("realistic", {"realistic": True}),
        ("real bg, synthetic tree", {"background": background, "background_fov": fov}),
        ("real bg, hepatic tree", {"background": background, "background_fov": fov,
                                   "realistic": True}),
    ]


def _fmt(v: float, digits: int = 2) -> str:
    return "–" if v is None or (isinstance(v, float) and math.isnan(v)) else f"{v:.{digits}f}"


def table(columns: list[tuple[str, Realism | None, float]]) -> str:
    """Markdown table: one column per run, one row per statistic."""
    rows: list[tuple[str, list[str]]] = []

    def add(name: str, get, digits: int = 2) -> None:
        rows.append((name, [_fmt(get(r), digits) if r is not None else "–"
                            for _, r, _ in columns]))

    rows.append(("noise std (grey levels)", [_fmt(n) for _, _, n in columns]))
    add("vessel contrast, ring − artery (grey levels)", lambda r: r.contrast, 1)
    add("vessel contrast, relative to ring", lambda r: r.contrast_relative, 3)
    add("vessel contrast, peak (darkest 10 %)", lambda r: r.contrast_peak, 3)
    for i, (lo, hi) in enumerate(HALFWIDTH_BINS):
        add(f"artery/ring ratio, half-width {lo}-{hi} px",
            lambda r, i=i: r.ratio_by_halfwidth[i], 3)
    add("artery mask (px)", lambda r: float(r.artery_px), 0)
    for i, p in enumerate((10, 50, 90)):
        add(f"Sato on arteries, p{p}", lambda r, i=i: r.vesselness_in[i])
    for i, p in enumerate((50, 90, 99)):
        add(f"Sato off arteries, p{p}", lambda r, i=i: r.vesselness_out[i])
    head = "| statistic | " + " | ".join(name for name, _, _ in columns) + " |"
    sep = "|---|" + "---:|" * len(columns)
    body = ["| " + name + " | " + " | ".join(vals) + " |" for name, vals in rows]
    return "\n".join([head, sep, *body])


def _label(img: np.ndarray, text: str) -> np.ndarray:
    out = cv2.cvtColor(img, cv2.COLOR_GRAY2BGR)
    cv2.putText(out, text, (12, 500), cv2.FONT_HERSHEY_SIMPLEX, 0.55, (255, 255, 255), 1,
                cv2.LINE_AA)
    return out


def preview(path: pathlib.Path, real: np.ndarray, seed: int, background: np.ndarray,
            fov: np.ndarray) -> None:
    """Real before-contrast and filled frames above; the phantom's live and reference below."""
    ph = make_phantom(seed=seed, background=background, background_fov=fov, realistic=True)
    live = ph.contrast.size - 1 - int(np.argmax(ph.respiratory_state[::-1]))
    top = np.concatenate([_label(real[8], "real RCA run, frame 8 (before contrast)"),
                          _label(real[FILLED], f"real RCA run, frame {FILLED} (filled)")], 1)
    bottom = np.concatenate([
        _label(ph.frames[live], f"phantom on real background, live frame {live}"),
        _label(ph.frames[ph.reference], f"phantom, reference frame {ph.reference}")], 1)
    path.parent.mkdir(parents=True, exist_ok=True)
    cv2.imwrite(str(path), np.concatenate([top, bottom], 0))
    print(f"wrote {path}")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--data", default="/work/shared/data", help="shared data folder")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--preview", type=pathlib.Path, default=None,
                    help="write the side-by-side PNG here")
    args = ap.parse_args()
    data = pathlib.Path(args.data)
    real = load_sequence(data / RCA).frames
    background = real[BEFORE]
    exposed = detect_field_of_view(background, margin_px=0)
    fov = rca_background_fov(background)

    columns: list[tuple[str, Realism | None, float]] = []
    r = measure_realism(background, real[FILLED], exposed)
    columns.append((f"real RCA (f{BEFORE.start}-{BEFORE.stop - 1}, f{FILLED})", r, r.noise_std))
    xa = load_sequence(data / XA12).frames
    columns.append(("real XA 12x", None, noise_std(xa, detect_field_of_view(xa, margin_px=0))))
    for name, kwargs in phantom_modes(args.seed, background, fov):
        t0 = time.perf_counter()
        ph = make_phantom(seed=args.seed, **kwargs)
        dt = time.perf_counter() - t0
        live = ph.frames[~ph.contrast]
        r = measure_realism(live, ph.frames[ph.reference], ph.fov_mask)
        columns.append((name, r, r.noise_std))
        print(f"# {name}: make_phantom {dt:.1f} s ({ph.n_frames} frames)")
    print()
    print(table(columns))
    print()
    print("Phantoms: seed", args.seed, "defaults (60 frames, 14 contrasted); noise on the live "
          "frames, contrast on the reference. Real RCA: noise on frames 0-12, contrast on "
          "frame 50; XA 12x: noise on its 12 frames.")
    if args.preview is not None:
        preview(args.preview, real, args.seed, background, fov)


if __name__ == "__main__":
    main()

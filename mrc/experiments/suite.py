"""The paper's experiments on a set of sequences: ``mrc evaluate-suite``.

Every method (MRC as published, MRC's ``robust`` preset and the baselines) runs on every
sequence (phantom seeds rendered in memory, or phantom-format folders with ``truth.npz``),
the live frames are scored against the true masks (R and MD, Eqs. (8)-(9)) and
:mod:`mrc.experiments.report` writes the paper's tables (Tables III-VI) and box plots (Figures
4-5) as Markdown, CSV and PNG.

Not in the paper: optional failure-case sequences (``stress``): each sequence again with a
failure injected into the second half of its live frames (:func:`mrc.phantom.stress.stress`:
a bulk shift, a noise burst, a deeper breath; named ``syn-0+shift``...), run with the
methods that have an expected error (:mod:`mrc.confidence`), to score the low-confidence
alarm where the training never saw the motion. They are kept apart from the paper's tables
(:attr:`SuiteResult.stress_sequences`).

Sequences run in parallel as Dask tasks, one per sequence (the machinery of ``mrc batch``,
:mod:`mrc.batch.cluster`: an embedded ``LocalCluster`` or an existing scheduler); one
progress line per finished sequence x method goes to stderr. A method that refuses a sequence
(:class:`~mrc.errors.UnsupportedMethodError`, e.g. CRD without a diaphragm) or cannot be
fitted on it (another :class:`~mrc.errors.MRCError`) is recorded with its reason and shown
as ``-`` in the tables; any other exception is a bug and propagates.

Convention: frame indices are positions in the whole sequence; MD in millimetres.

Examples
--------
>>> parse_seeds("0-2,5", "seeds")
(0, 1, 2, 5)
>>> parse_stress("shift,noise")
('shift', 'noise')
>>> [s.name for s in stress_specs(phantom_specs([0], []), ["shift"])]
['syn-0+shift']
"""

from __future__ import annotations

import math
import os
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

import numpy as np

from mrc._logs import engine_log_quiet
from mrc._progress import Progress, silenced, write
from mrc._progress import progress as show_progress
from mrc.errors import InputError, MRCError, UnsupportedMethodError
from mrc.methods import ABLATION, DEFAULT_METHODS, VARIANTS, Variant, parse_labels
from mrc.phantom.stress import STRESS_KINDS

__all__ = [
    "SequenceInfo",
    "SequenceSpec",
    "SuiteResult",
    "VariantResult",
    "confidence_labels",
    "discover_folders",
    "evaluate_sequence",
    "parse_seeds",
    "parse_stress",
    "phantom_specs",
    "run_evaluations",
    "run_suite",
    "stress_specs",
]


@dataclass(frozen=True)
class SequenceSpec:
    """Where a sequence comes from: a phantom seed (rendered in memory) or a folder.

    Attributes
    ----------
    name : str
        Column name in the tables (``syn-0``, ``real-2`` or the folder name).
    seed : int or None
        Phantom seed; None for a folder.
    realistic : bool
        Realistic phantom (real hepatic tree and breathing).
    size, n_frames, n_contrast : int
        Phantom geometry (ignored for folders).
    path : str or None
        Phantom-format folder with ``truth.npz``.
    stress : str
        ``""`` (the sequence as it is) or a failure case of
        :data:`mrc.phantom.stress.STRESS_KINDS` injected into the second half of the live
        frames (:func:`stress_specs`).
    severity : float
        Scale of that failure (``mrc.phantom.stress.stress``'s ``severity``).
    heart_rate_bpm : float or None
        A beating phantom (``make_phantom(heart_rate_bpm=...)``) at this heart rate; None
        for breathing only.
    """

    name: str
    seed: int | None = None
    realistic: bool = False
    size: int = 512
    n_frames: int = 60
    n_contrast: int = 14
    path: str | None = None
    stress: str = ""
    severity: float = 1.0
    heart_rate_bpm: float | None = None

    @property
    def kind(self) -> str:
        """``"synthetic"``, ``"realistic"``, ``"beating"`` or ``"folder"``."""
        if self.path is not None:
            return "folder"
        if self.heart_rate_bpm is not None:
            return "beating"
        return "realistic" if self.realistic else "synthetic"


@dataclass(frozen=True)
class SequenceInfo:
    """What was run on: size, frames, spacing, and the phantom's diaphragm flag.

    ``stress`` is ``""`` for a sequence as it is, else the failure injected into its
    ``stressed_frames`` (of the sequence ``base``, at ``severity``; :func:`stress_specs`).
    """

    name: str
    kind: str
    source: str
    shape: tuple[int, int, int]
    n_live: int
    pixel_spacing_mm: float | None
    reference: int
    contrast_frames: tuple[int, ...]
    diaphragm_visible: bool | None
    stress: str = ""
    stressed_frames: tuple[int, ...] = ()
    base: str = ""
    severity: float = 1.0
    seed: int | None = None


@dataclass(frozen=True)
class VariantResult:
    """One method on one sequence, scored on the live frames.

    ``status`` is ``"ok"``, ``"refused"`` (:class:`~mrc.errors.UnsupportedMethodError`) or
    ``"failed"`` (another :class:`~mrc.errors.MRCError` while fitting); ``reason`` says why.
    Per-frame arrays cover the live frames in order (``frames``); ``md`` is NaN where the
    frame has no roadmap. ``lost_frames`` are the frames the method reported lost (R = 0,
    MD excluded; ``lost_reasons`` says why, frame by frame). Times: ``learning_time_s`` as
    reported by the method, ``pred_s`` per live frame in seconds.

    Not in the paper (:mod:`mrc.confidence`): ``expected_error`` is the expected MD of each
    live frame in ``unit`` (NaN where undefined: a lost frame, a method without a
    calibration), ``low_confidence`` the alarm (a fallback tier, or the expected error over
    1 mm; 3 px without a pixel spacing) and ``confidence_reason`` why, frame by frame.
    """

    sequence: str
    label: str
    status: str
    reason: str = ""
    unit: str = "mm"
    frames: np.ndarray = field(default_factory=lambda: np.empty(0, np.int64))
    md: np.ndarray = field(default_factory=lambda: np.empty(0))
    r: np.ndarray = field(default_factory=lambda: np.empty(0))
    lost_frames: tuple[int, ...] = ()
    lost_reasons: tuple[str, ...] = ()
    learning_time_s: float = float("nan")
    pred_s: np.ndarray = field(default_factory=lambda: np.empty(0))
    wall_s: float = 0.0
    expected_error: np.ndarray = field(default_factory=lambda: np.empty(0))
    low_confidence: np.ndarray = field(default_factory=lambda: np.empty(0, bool))
    confidence_reason: tuple[str, ...] = ()

    @property
    def ok(self) -> bool:
        """The method ran on the sequence."""
        return self.status == "ok"

    @property
    def n_no_roadmap(self) -> int:
        """Live frames without a roadmap (lost or empty), excluded from MD."""
        return int((~np.isfinite(self.md)).sum())


@dataclass(frozen=True)
class SuiteResult:
    """Everything a suite run produced, in sequence order then label order.

    ``sequences`` and ``results`` are the paper's tables; the failure-case sequences
    (``stress``) and their results are kept apart in ``stress_sequences`` and
    ``stress_results`` (run with ``stress_labels``), so the paper's tables stay those of
    the sequences as they are.
    """

    sequences: tuple[SequenceInfo, ...]
    results: tuple[VariantResult, ...]
    methods: tuple[str, ...]
    ablation: bool
    wall_s: float
    jobs: int
    stress_sequences: tuple[SequenceInfo, ...] = ()
    stress_results: tuple[VariantResult, ...] = ()
    stress_labels: tuple[str, ...] = ()

    def get(self, sequence: str, label: str) -> VariantResult | None:
        """The result of ``label`` on ``sequence`` (None when it was not run)."""
        for res in (*self.results, *self.stress_results):
            if res.sequence == sequence and res.label == label:
                return res
        return None

    @property
    def labels(self) -> tuple[str, ...]:
        """Every label that ran: the methods, then the ablation rows not among them."""
        extra = [lab for _, lab in ABLATION if self.ablation and lab not in self.methods]
        return (*self.methods, *extra)


# --- arguments ---------------------------------------------------------------------------


def parse_seeds(text: str | None, name: str) -> tuple[int, ...]:
    """Parse ``"A-B"`` (inclusive), ``"A,B,C"``, a mix, or ``"none"``/``""`` into seeds.

    Examples
    --------
    >>> parse_seeds("3,0-1", "seeds")
    (0, 1, 3)
    >>> parse_seeds("none", "seeds")
    ()
    """
    if text is None or text.strip().lower() in ("", "none"):
        return ()
    seeds: set[int] = set()
    for chunk in text.split(","):
        chunk = chunk.strip()
        try:
            a, b = (int(v) for v in chunk.split("-", 1)) if "-" in chunk else (int(chunk),) * 2
        except ValueError:
            raise InputError(
                f"{name}: expected seeds as A-B, A,B,C or 'none' (integers >= 0), got {text!r}",
                param=name,
            ) from None
        if b < a:
            raise InputError(f"{name}: range {chunk!r} ends before it starts", param=name)
        seeds.update(range(a, b + 1))
    if min(seeds) < 0:
        raise InputError(f"{name}: seeds must be >= 0, got {min(seeds)}", param=name)
    return tuple(sorted(seeds))


def parse_stress(text: str | Sequence[str] | None) -> tuple[str, ...]:
    """Failure cases from ``"shift,noise"``, ``"all"`` or ``"none"``/``""`` (none).

    Examples
    --------
    >>> parse_stress("all")
    ('shift', 'noise', 'deeper')
    >>> parse_stress(None)
    ()
    """
    if text is None:
        return ()
    items = text.split(",") if isinstance(text, str) else list(text)
    kinds: list[str] = []
    for item in (str(s).strip() for s in items):
        if item in ("", "none"):
            continue
        if item == "all":
            kinds += STRESS_KINDS
        elif item in STRESS_KINDS:
            kinds.append(item)
        else:
            raise InputError(
                f"stress: unknown failure case {item!r}; expected some of "
                f"{', '.join(STRESS_KINDS)}, 'all' or 'none'",
                param="stress",
            )
    return tuple(dict.fromkeys(kinds))


def stress_specs(
    specs: Sequence[SequenceSpec], kinds: Sequence[str], *, severity: float = 1.0
) -> list[SequenceSpec]:
    """Each spec again with each failure case, named ``"<name>+<kind>"`` (spec order).

    Parameters
    ----------
    specs : sequence of SequenceSpec
        Sequences as they are (phantom seeds or folders with ``truth.npz``).
    kinds : sequence of str
        From :func:`parse_stress`.
    severity : float
        Scale of the failures (> 0; 1 is :func:`mrc.phantom.stress.stress`'s default).
    """
    kinds = parse_stress(kinds)
    if (isinstance(severity, bool) or not isinstance(severity, (int, float))
            or not math.isfinite(severity) or severity <= 0):
        raise InputError(
            f"stress_severity: expected a positive number, got {severity!r}",
            param="stress_severity",
        )
    stressed = [s for s in specs if s.stress]
    if stressed:
        raise InputError(f"specs: {stressed[0].name} is already a failure case", param="specs")
    return [replace(s, name=f"{s.name}+{k}", stress=k, severity=float(severity))
            for s in specs for k in kinds]


def confidence_labels(labels: Sequence[str]) -> tuple[str, ...]:
    """The rows of ``labels`` whose method has an expected error (a calibration in
    :func:`mrc.confidence.load_calibration`; a method without one is left out).

    Examples
    --------
    >>> confidence_labels(["mrc", "mrc-robust"])
    ('mrc', 'mrc-robust')
    """
    from mrc.confidence import calibration_key, load_calibration

    cals = load_calibration()
    return tuple(lab for lab in labels if calibration_key(
        VARIANTS[lab].method, VARIANTS[lab].config()) in cals)


def phantom_specs(
    seeds: Sequence[int],
    realistic_seeds: Sequence[int],
    *,
    size: int = 512,
    n_frames: int = 60,
    n_contrast: int = 14,
    beating_seeds: Sequence[int] = (),
    heart_rate_bpm: float = 72.0,
) -> list[SequenceSpec]:
    """Specs of synthetic (``syn-S``), realistic (``real-S``) then beating (``beat-S``:
    synthetic, beating at ``heart_rate_bpm`` on top of the breathing) phantom sequences."""
    if size not in (512, 1024):
        raise InputError(f"size: expected 512 or 1024, got {size}", param="size")
    if not 3 <= n_contrast < n_frames:
        raise InputError(
            f"n_contrast: need 3 <= n_contrast < n_frames, got n_contrast={n_contrast} and "
            f"n_frames={n_frames}",
            param="n_contrast",
        )
    common = {"size": size, "n_frames": n_frames, "n_contrast": n_contrast}
    return [SequenceSpec(f"syn-{s}", seed=s, **common) for s in seeds] + [
        SequenceSpec(f"real-{s}", seed=s, realistic=True, **common) for s in realistic_seeds
    ] + [
        SequenceSpec(f"beat-{s}", seed=s, heart_rate_bpm=float(heart_rate_bpm), **common)
        for s in beating_seeds
    ]


def _is_sequence_folder(p: Path) -> bool:
    """A phantom folder with its truth (:func:`mrc.phantom.is_phantom_folder`)."""
    from mrc.phantom import is_phantom_folder

    return is_phantom_folder(p) and (p / "truth.npz").is_file()


def discover_folders(folders: Sequence[str | os.PathLike]) -> list[SequenceSpec]:
    """Sequences of phantom-format folders.

    Each argument is a sequence folder itself (``truth.npz`` and ``meta.json``) or a folder
    whose subfolders are; names are the folder names and must be unique.
    """
    specs: list[SequenceSpec] = []
    for folder in folders:
        p = Path(folder)
        if not p.is_dir():
            raise InputError(f"{p}: not a folder")
        found = [p] if _is_sequence_folder(p) else sorted(
            c for c in p.iterdir() if _is_sequence_folder(c)
        )
        if not found:
            raise InputError(
                f"{p}: no sequence folder with truth.npz and meta.json (write phantoms with "
                "`mrc phantom OUT_DIR`, or omit FOLDER to use phantom seeds)"
            )
        specs.extend(SequenceSpec(c.name, path=str(c)) for c in found)
    names = [s.name for s in specs]
    dup = next((n for n in names if names.count(n) > 1), None)
    if dup is not None:
        raise InputError(f"two sequence folders are both named {dup!r}; rename one")
    return specs


# --- one sequence ------------------------------------------------------------------------


@dataclass(frozen=True)
class _Loaded:
    frames: np.ndarray
    reference: int
    contrast_frames: tuple[int, ...]
    mask: np.ndarray
    fov_mask: np.ndarray | None
    true_masks: np.ndarray
    info: SequenceInfo
    cardiac_phase: np.ndarray | None = None


def _load_phantom(spec: SequenceSpec) -> _Loaded:
    """Render a phantom seed in memory."""
    from mrc.phantom import make_phantom

    beat = {} if spec.heart_rate_bpm is None else {"heart_rate_bpm": spec.heart_rate_bpm}
    ph = make_phantom(
        seed=spec.seed, size=spec.size, realistic=spec.realistic,
        n_frames=spec.n_frames, n_contrast=spec.n_contrast, **beat,
    )
    source = f"make_phantom(seed={spec.seed}, realistic={spec.realistic}, size={spec.size}"
    source += f", heart_rate_bpm={spec.heart_rate_bpm:g})" if beat else ")"
    frames, true_masks, stressed = _stressed(
        spec, ph.frames, ph.true_masks, ph.true_displacement, ph.contrast_frames)
    return _loaded(
        spec, frames=frames, reference=ph.reference, contrast_frames=ph.contrast_frames,
        mask=ph.reference_mask, fov_mask=ph.fov_mask, true_masks=true_masks,
        spacing=ph.pixel_spacing_mm, source=source + _stress_note(spec),
        diaphragm=bool(ph.diaphragm_visible), stressed=stressed,
        cardiac_phase=ph.cardiac_phase if beat else None,
    )


def _stressed(
    spec: SequenceSpec,
    frames: np.ndarray,
    true_masks: np.ndarray,
    displacement: np.ndarray | None,
    contrast_frames: Sequence[int],
) -> tuple[np.ndarray, np.ndarray, tuple[int, ...]]:
    """Frames and truth with ``spec.stress`` injected (unchanged without), and the frames
    it changed."""
    if not spec.stress:
        return frames, true_masks, ()
    from mrc.phantom.stress import stress

    if displacement is None:
        raise InputError(f"{spec.name}: no true displacement to inject {spec.stress!r} with")
    live = [i for i in range(frames.shape[0]) if i not in set(contrast_frames)]
    f, m, changed = stress(spec.stress, frames, true_masks, displacement, live,
                           seed=spec.seed or 0, severity=spec.severity)
    return f, m, tuple(int(i) for i in np.flatnonzero(changed))


def _stress_note(spec: SequenceSpec) -> str:
    return f" + stress({spec.stress!r}, severity={spec.severity:g})" if spec.stress else ""


def _load_folder(spec: SequenceSpec) -> _Loaded:
    """Read a phantom-format folder and its truth."""
    from mrc.io import load_sequence
    from mrc.phantom import load_truth

    seq = load_sequence(spec.path)
    t = load_truth(spec.path)
    if seq.reference is None or seq.contrast_frames is None or seq.mask is None:
        raise InputError(f"{spec.path}: not a phantom folder (no reference, frames or mask)")
    frames, true_masks, stressed = seq.frames, t.masks, ()
    if spec.stress and t.masks.shape == seq.frames.shape:
        frames, true_masks, stressed = _stressed(
            spec, seq.frames, t.masks, t.displacement, seq.contrast_frames)
    return _loaded(
        spec, frames=frames, reference=int(seq.reference),
        contrast_frames=seq.contrast_frames, mask=seq.mask, fov_mask=seq.fov_mask,
        true_masks=true_masks, spacing=seq.pixel_spacing_mm or t.pixel_spacing_mm,
        source=str(spec.path) + _stress_note(spec), diaphragm=None, stressed=stressed,
        cardiac_phase=_file_heartbeat(seq),
    )


def _file_heartbeat(seq: Any) -> np.ndarray | None:
    """The cardiac phase a folder's file times (a beating phantom's R waves), else None:
    the suite never gates on an image estimate (as ``--method auto``)."""
    from mrc.cardiac import cardiac_phase

    try:
        heart = cardiac_phase(seq, mode="dicom")
    except InputError:
        return None
    return heart.phase if heart.has_heartbeat else None


def _loaded(
    spec: SequenceSpec,
    *,
    frames: np.ndarray,
    reference: int,
    contrast_frames: Sequence[int],
    mask: np.ndarray,
    fov_mask: np.ndarray | None,
    true_masks: np.ndarray,
    spacing: float | None,
    source: str,
    diaphragm: bool | None,
    stressed: tuple[int, ...] = (),
    cardiac_phase: np.ndarray | None = None,
) -> _Loaded:
    """Check the truth against the frames and describe the sequence."""
    if true_masks.shape != frames.shape:
        raise InputError(
            f"{spec.name}: truth masks {true_masks.shape} do not match the frames {frames.shape}"
        )
    cf = tuple(contrast_frames)
    info = SequenceInfo(
        name=spec.name, kind=spec.kind, source=source, shape=tuple(frames.shape),
        n_live=frames.shape[0] - len(set(cf)), pixel_spacing_mm=spacing,
        reference=int(reference), contrast_frames=cf, diaphragm_visible=diaphragm,
        stress=spec.stress, stressed_frames=stressed,
        base=spec.name.rsplit("+", 1)[0] if spec.stress else "", severity=spec.severity,
        seed=spec.seed,
    )
    return _Loaded(frames, int(reference), cf, mask, fov_mask, true_masks, info, cardiac_phase)


def _load(spec: SequenceSpec) -> _Loaded:
    return _load_phantom(spec) if spec.path is None else _load_folder(spec)


def _progress_line(res: VariantResult) -> str:
    head = f"{res.sequence:>10s} {res.label:<12s}"
    if not res.ok:
        return f"{head} {res.status}: {res.reason}"
    md = res.md[np.isfinite(res.md)]
    md_text = f"{md.mean():.3f}" if md.size else "  nan"
    return (
        f"{head} MD {md_text} {res.unit}  R {res.r.mean():.3f}  lost {len(res.lost_frames)}/"
        f"{len(res.frames)}  learn {res.learning_time_s:.3f} s  "
        f"{1e3 * res.pred_s.mean():.1f} ms/frame  ({res.wall_s:.1f} s)"
    )


def _run_variant(data: _Loaded, variant: Variant) -> VariantResult:
    from mrc.metrics import score_run
    from mrc.run import run_sequence

    t0 = time.perf_counter()
    name = data.info.name
    reasons: dict[int, str] = {}

    def on_frame(i: int, pred) -> None:
        if pred.lost:
            reasons[i] = pred.lost_reason

    try:
        run = run_sequence(
            data.frames, reference=data.reference, contrast_frames=data.contrast_frames,
            mask=data.mask, method=variant.method, config=variant.config(),
            fov_mask=data.fov_mask, on_frame=on_frame,
            pixel_spacing_mm=data.info.pixel_spacing_mm, cardiac_phase=data.cardiac_phase,
        )
    except UnsupportedMethodError as exc:
        return VariantResult(name, variant.label, "refused", str(exc),
                             wall_s=time.perf_counter() - t0)
    except MRCError as exc:
        return VariantResult(name, variant.label, "failed", f"{type(exc).__name__}: {exc}",
                             wall_s=time.perf_counter() - t0)
    live = run.live_frames
    spacing = data.info.pixel_spacing_mm
    scores = score_run(run.masks, data.true_masks, live,
                       pixel_spacing_mm=data.info.pixel_spacing_mm, lost=run.lost)
    return VariantResult(
        sequence=name,
        label=variant.label,
        status="ok",
        unit=scores[0].unit if scores else "mm",
        frames=np.asarray(live, np.int64),
        md=np.array([s.md for s in scores], float),
        r=np.array([0.0 if np.isnan(s.r) else s.r for s in scores], float),
        lost_frames=tuple(int(i) for i in live[run.lost[live]]),
        lost_reasons=tuple(reasons.get(int(i), "") for i in live[run.lost[live]]),
        learning_time_s=float(run.learning_time_s),
        pred_s=np.asarray(run.ms_per_frame[live], float) / 1e3,
        wall_s=time.perf_counter() - t0,
        expected_error=run.expected_error_px[live] * (1.0 if spacing is None else spacing),
        low_confidence=run.low_confidence[live] & ~run.lost[live],
        confidence_reason=tuple(str(r) for r in run.confidence_reason[live]),
    )


def evaluate_sequence(
    spec: SequenceSpec,
    labels: Sequence[str],
    *,
    progress: bool = True,
    on_result: Callable[[VariantResult], None] | None = None,
) -> tuple[SequenceInfo, list[VariantResult]]:
    """Run every row ``labels`` on one sequence and score its live frames.

    Parameters
    ----------
    spec : SequenceSpec
    labels : sequence of str
        Keys of :data:`mrc.methods.VARIANTS`.
    progress : bool
        Print one line per finished method to stderr.
    on_result : callable, optional
        Called with each method's result as it finishes.

    Returns
    -------
    SequenceInfo, list of VariantResult
    """
    data = _load(spec)
    if data.info.n_live == 0:
        raise InputError(f"{spec.name}: every frame is contrasted; no live frame to score")
    results = []
    with engine_log_quiet():
        for label in labels:
            res = _run_variant(data, VARIANTS[label])
            results.append(res)
            if progress:
                write(_progress_line(res))
            if on_result is not None:
                on_result(res)
    return data.info, results


def _evaluate_task(item: tuple[SequenceSpec, tuple[str, ...], int]) -> tuple[
        SequenceInfo, list[VariantResult]]:
    """What a Dask worker runs: :func:`evaluate_sequence` with OpenCV limited to the
    worker's share of the cores (progress lines are printed by the client)."""
    import cv2

    spec, labels, threads = item
    cv2.setNumThreads(threads)
    with silenced():  # the client shows the suite's progress
        return evaluate_sequence(spec, labels, progress=False)


def run_evaluations(
    specs: Sequence[SequenceSpec],
    labels: Sequence[str],
    *,
    jobs: int = 1,
    progress: bool = True,
    on_sequence: Callable[[int, int, SequenceInfo, float], None] | None = None,
    stress_labels: Sequence[str] | None = None,
    scheduler: str | None = None,
) -> list[tuple[SequenceInfo, list[VariantResult]]]:
    """:func:`evaluate_sequence` over many sequences, ``jobs`` Dask workers at a time.

    Results come back in the order of ``specs``. With ``jobs > 1`` (or a ``scheduler``)
    the sequences run as Dask tasks (:func:`mrc.batch.cluster.open_client`, the machinery
    of ``mrc batch``): on an embedded ``LocalCluster`` of ``jobs`` worker processes, one
    sequence at a time each, OpenCV limited to ``cpu_count // jobs`` threads so concurrent
    sequences do not oversubscribe the cores; or on the cluster of ``scheduler``
    (``tcp://HOST:8786``; default ``$MRC_DASK_SCHEDULER`` when ``jobs > 1``). The
    progress lines are printed here as the sequences finish, with the progress of the
    (sequence, method) runs (:func:`mrc._progress.progress`: a bar on a terminal, plain
    lines elsewhere). ``stress_labels`` (default
    ``labels``) are the rows run on the failure-case specs (``spec.stress``).
    """
    if isinstance(jobs, bool) or not isinstance(jobs, int) or jobs < 1:
        raise InputError(f"jobs: expected a positive int, got {jobs!r}", param="jobs")
    if not specs:
        raise InputError(
            "specs: no sequences to evaluate; give phantom seeds (phantom_specs) or phantom "
            "folders (discover_folders)",
            param="specs",
        )
    per_spec = [tuple(stress_labels if s.stress and stress_labels is not None else labels)
                for s in specs]
    total = sum(len(lab) for lab in per_spec)
    with show_progress(total, "mrc evaluate-suite", unit="run", enabled=progress) as bar:
        if scheduler is None and (jobs == 1 or len(specs) == 1):
            return _evaluate_here(specs, per_spec, progress=progress, on_sequence=on_sequence,
                                  bar=bar)
        return _evaluate_on_dask(specs, per_spec, jobs=jobs, scheduler=scheduler,
                                 progress=progress, on_sequence=on_sequence, bar=bar)


def _evaluate_here(
    specs: Sequence[SequenceSpec],
    labels: Sequence[Sequence[str]],
    *,
    progress: bool,
    on_sequence: Callable[[int, int, SequenceInfo, float], None] | None,
    bar: Progress,
) -> list[tuple[SequenceInfo, list[VariantResult]]]:
    """:func:`evaluate_sequence` over the specs (``labels[i]`` on ``specs[i]``), one after
    the other, in this process; ``bar`` counts the (sequence, method) runs."""

    def on_result(res: VariantResult) -> None:
        if progress:
            bar.note(_progress_line(res))
        bar.advance()

    out = []
    t_start = time.perf_counter()
    for spec, spec_labels in zip(specs, labels, strict=True):
        out.append(evaluate_sequence(spec, spec_labels, progress=False, on_result=on_result))
        if on_sequence is not None:
            on_sequence(len(out), len(specs), out[-1][0], time.perf_counter() - t_start)
    return out


def _evaluate_on_dask(
    specs: Sequence[SequenceSpec],
    labels: Sequence[Sequence[str]],
    *,
    jobs: int,
    scheduler: str | None,
    progress: bool,
    on_sequence: Callable[[int, int, SequenceInfo, float], None] | None,
    bar: Progress,
) -> list[tuple[SequenceInfo, list[VariantResult]]]:
    """:func:`evaluate_sequence` over the specs (``labels[i]`` on ``specs[i]``), one Dask
    task per sequence; the first task that raises stops the suite with its error. ``bar``
    counts the (sequence, method) runs."""
    from mrc.batch.cluster import cpu_count, open_client, resolve_scheduler, stream

    address = resolve_scheduler(scheduler)
    threads = 1 if address is not None else max(1, cpu_count() // jobs)
    items = [(spec, tuple(labels[i]), threads) for i, spec in enumerate(specs)]
    out: list[Any] = [None] * len(specs)
    t_start = time.perf_counter()
    workers = None if address is not None else min(jobs, len(specs))
    with open_client(address, workers=workers) as client:
        for i, result, error in stream(client, _evaluate_task, items):
            if error is not None:
                raise error
            out[i] = result
            if progress:
                for res in result[1]:
                    bar.note(_progress_line(res))
            bar.advance(len(result[1]))
            if on_sequence is not None:
                n_done = sum(r is not None for r in out)
                on_sequence(n_done, len(specs), result[0], time.perf_counter() - t_start)
    return out


# --- the suite ---------------------------------------------------------------------------


def run_suite(
    specs: Sequence[SequenceSpec],
    methods: Sequence[str] = DEFAULT_METHODS,
    *,
    ablation: bool = True,
    jobs: int = 1,
    progress: bool = True,
    stress: Sequence[str] | str | None = (),
    stress_severity: float = 1.0,
    scheduler: str | None = None,
) -> SuiteResult:
    """Run every method (and the ablation rows) on every sequence.

    Parameters
    ----------
    specs : sequence of SequenceSpec
        From :func:`phantom_specs` and/or :func:`discover_folders`.
    methods : sequence of str
        Rows of the main tables (keys of :data:`mrc.methods.VARIANTS`).
    ablation : bool
        Also run the rows of Table VI (:data:`mrc.methods.ABLATION`).
    jobs : int
        Dask worker processes of the local cluster (1: in this process).
    progress : bool
        Progress lines on stderr.
    stress : sequence of str or str
        Failure cases (:func:`parse_stress`: ``"shift"``, ``"noise"``, ``"deeper"``,
        ``"all"``): each sequence is also run with each of them injected
        (:func:`stress_specs`), by the methods that have an expected error
        (:func:`confidence_labels`). None by default.
    stress_severity : float
        Scale of the failures (> 0).
    scheduler : str, optional
        An existing Dask scheduler (``tcp://HOST:8786``) to run the sequences on, in place
        of the local cluster (:func:`run_evaluations`).

    Returns
    -------
    SuiteResult
    """
    methods = parse_labels(methods, known=VARIANTS)
    kinds = parse_stress(stress)
    extra = stress_specs(specs, kinds, severity=stress_severity)
    stress_labels = confidence_labels(methods) if kinds else ()
    if kinds and not stress_labels:
        raise InputError(
            f"stress: none of the methods ({', '.join(methods)}) has an expected error to "
            f"score on the failure cases; add mrc or mrc-robust",
            param="stress",
        )
    names = [s.name for s in specs]
    dup = next((n for n in names if names.count(n) > 1), None)
    if dup is not None:
        raise InputError(f"two sequences are both named {dup!r}")
    labels = list(methods)
    if ablation:
        labels += [lab for _, lab in ABLATION if lab not in labels]

    def on_sequence(n_done: int, n_all: int, info: SequenceInfo, elapsed: float) -> None:
        if progress:
            write(f"[{n_done}/{n_all}] {info.name} done ({elapsed:.0f} s elapsed)")

    t0 = time.perf_counter()
    done = run_evaluations([*specs, *extra], labels, jobs=jobs, progress=progress,
                           on_sequence=on_sequence, stress_labels=stress_labels,
                           scheduler=scheduler)
    clean, stressed = done[:len(specs)], done[len(specs):]
    return SuiteResult(
        sequences=tuple(info for info, _ in clean),
        results=tuple(r for _, rs in clean for r in rs),
        methods=tuple(methods),
        ablation=ablation,
        wall_s=time.perf_counter() - t0,
        jobs=jobs,
        stress_sequences=tuple(info for info, _ in stressed),
        stress_results=tuple(r for _, rs in stressed for r in rs),
        stress_labels=stress_labels,
    )

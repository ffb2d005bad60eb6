"""The state of one browser tab (:class:`Session`), as plain Python (no Gradio).

One :class:`Session` per browser tab, each with its own working folder under
``<app folder>/mrc-sessions/<id>/`` (``id``: 32 random hex digits, never shown to another
session). The session functions of :mod:`mrc_viewer.app` take the session and plain
values, change it, and return what the page shows; user mistakes raise
:class:`mrc.errors.MRCError` with a one-line message (:func:`describe_error`).
:class:`ViewSettings` holds what the viewer shows (never an input of a run);
:class:`ViewerEventGate` tells a click on the viewer's timeline from the viewer's own time
changes; :class:`AlarmSettings` is the low-confidence alarm the next run uses (the one
place the app decides a run's :class:`~mrc.confidence.ConfidencePolicy`);
:class:`RunOutcome` is what a run produced.

This module imports nothing of the app's view, streams or layout.
"""

from __future__ import annotations

import os
import re
import time
import uuid
from dataclasses import MISSING, dataclass, field, fields
from pathlib import Path
from typing import Any

import numpy as np

from mrc import auto
from mrc.cardiac import CardiacPhase, cycle_note
from mrc.confidence import ConfidencePolicy
from mrc.config import DEFAULT_PRESET, MRCConfig
from mrc.errors import InputError, MRCError
from mrc.inputs import build_config
from mrc.methods import AUTO_METHOD
from mrc.run import RunResult, confidence_policy
from mrc.summary import RunSummary
from mrc_viewer.record.entities import Layers

__all__ = [
    "GRADIO_DIR",
    "INPUT_FIELDS",
    "REVIEWS_KEPT_DIR",
    "ROADMAP_OPACITY",
    "SESSIONS_DIR",
    "AlarmSettings",
    "RunOutcome",
    "RunSettings",
    "Session",
    "ViewSettings",
    "ViewerEventGate",
    "describe_error",
    "new_session",
    "recording_name",
]


SESSIONS_DIR = "mrc-sessions"
GRADIO_DIR = ".gradio"  # Gradio's upload and output cache, inside SESSIONS_DIR
REVIEWS_KEPT_DIR = "reviews-of-closed-sessions"  # under recordings/


@dataclass(frozen=True)
class AlarmSettings:
    """The low-confidence alarm of the next run: "the error is above X with probability p",
    held over ``hold_frames`` frames (:class:`mrc.confidence.ConfidencePolicy`).

    ``threshold_mm`` is X in mm (None: the policy's default, 1 mm, or 3 px for a sequence
    without pixel spacing, whose expected error is in pixels); ``probability`` is p, in
    (0, 1); ``hold_frames`` (>= 0) how long a flag holds (0: each frame on its own). A tab
    keeps its settings across inputs, as it keeps the reviewer's name, and a reload shows
    them again. The values are checked by :meth:`policy`, as the command line's
    ``--confidence-threshold-mm``, ``--confidence-probability`` and ``--confidence-hold``.

    Examples
    --------
    >>> AlarmSettings(threshold_mm=0.5, probability=0.1).policy(has_spacing=True).threshold_mm
    0.5
    >>> AlarmSettings(probability=1.5).policy(has_spacing=True)  # doctest: +ELLIPSIS
    Traceback (most recent call last):
    ...
    mrc.errors.InputError: probability: expected a probability p in (0, 1) ... got 1.5
    """

    threshold_mm: float | None = None
    probability: float = ConfidencePolicy.probability
    hold_frames: int = ConfidencePolicy.hold_frames

    @classmethod
    def from_controls(cls, threshold_mm: float | None, probability_pct: float | None,
                      hold_frames: float | None) -> AlarmSettings:
        """The settings of the page's controls: X in mm (empty or 0: the default), p in
        per cent (empty: the default), the hold in frames (a whole number; empty: the
        default); checked as a run checks them (a mm threshold without pixel spacing is
        refused by the run, which knows the sequence)."""
        default = cls()
        x = float(threshold_mm) if threshold_mm else None
        p = default.probability if probability_pct is None else float(probability_pct) / 100.0
        hold = default.hold_frames if hold_frames is None else hold_frames
        if isinstance(hold, float):
            if not hold.is_integer():
                raise InputError(f"hold_frames: expected a whole number of frames (>= 0), got "
                                 f"{hold:g}", param="hold_frames")
            hold = int(hold)
        settings = cls(threshold_mm=x, probability=p, hold_frames=hold)
        settings.policy(has_spacing=True)
        return settings

    def policy(self, *, has_spacing: bool) -> ConfidencePolicy:
        """The policy a run with (``has_spacing``) or without a pixel spacing uses
        (:func:`mrc.run.confidence_policy`); a mm threshold without spacing is refused."""
        return confidence_policy(True, threshold_mm=self.threshold_mm, has_spacing=has_spacing,
                                 probability=self.probability, hold_frames=self.hold_frames)


def _default_config() -> MRCConfig:
    return build_config(DEFAULT_PRESET)


@dataclass(frozen=True)
class RunSettings:
    """What the Run button would run, as the page's run controls last said: the method
    drop-down's value (``"auto"`` or a method), the configuration of the preset and the
    boxes (:func:`mrc.inputs.build_config`) and the methods side by side. The background
    fit (:mod:`mrc_viewer.app.prefit`) learns with them; a tab keeps them across inputs."""

    method: str = AUTO_METHOD
    config: MRCConfig = field(default_factory=_default_config)
    compare: tuple[str, ...] = ()


@dataclass
class RunOutcome:
    """What one run in the app produced: the run loop's results, and what the app adds.

    ``results`` holds the :class:`mrc.run.RunResult` of every method of the run (the
    graded ``method`` and those ``compared`` beside it); the per-frame arrays of the graded
    one are read from its result (:attr:`result`, :attr:`masks`, :attr:`lost`, ...), not
    copied. ``method`` is the method the run used: for the automatic choice, the one it
    resolved to (:func:`mrc.methods.resolve_method`), and ``method_note`` says which and
    why (``""`` for a method chosen by name). ``lost_reason`` (T,) says why the graded
    method has no roadmap on a frame (``Prediction.lost_reason``; "" elsewhere): the
    :class:`~mrc.run.RunResult` does not keep it, the app collects it as the run predicts.
    ``mask_file`` is the vessel mask the run used, saved as PNG when it started: the export
    copies this file. ``warnings`` are the engine's warnings during the run (shown in the
    summary); ``recording_id`` the Rerun recording it streamed; ``pixel_spacing_mm`` the
    sequence's (the unit of :attr:`expected_error`).
    """

    method: str
    recording: Path
    summary: RunSummary
    results: dict[str, RunResult]
    fps: float
    n_bytes: int
    pixel_spacing_mm: float | None = None
    mask_file: Path | None = None
    warnings: tuple[str, ...] = ()
    recording_id: str = ""
    compared: tuple[str, ...] = ()
    method_note: str = ""
    lost_reason: np.ndarray | None = None

    @property
    def methods(self) -> tuple[str, ...]:
        """Every method of the run, the graded one first (side by side in the viewer)."""
        return (self.method, *self.compared)

    @property
    def result(self) -> RunResult:
        """The graded method's :class:`~mrc.run.RunResult`."""
        return self.results[self.method]

    @property
    def masks(self) -> np.ndarray:
        """(T, H, W) bool: the graded method's roadmap of every frame."""
        return self.result.masks

    @property
    def lost(self) -> np.ndarray:
        """(T,) bool: frames without a roadmap."""
        return self.result.lost

    @property
    def low_confidence(self) -> np.ndarray:
        """(T,) bool: the run loop's alarm (a fallback tier, or the expected error over
        the threshold, or a flag held)."""
        return self.result.low_confidence

    @property
    def confidence_reason(self) -> np.ndarray:
        """(T,) str: why a frame is low-confidence ("" elsewhere)."""
        return self.result.confidence_reason

    @property
    def expected_error(self) -> np.ndarray:
        """(T,) float64: each frame's expected error in the summary's
        ``confidence_unit`` (mm; px without pixel spacing), NaN where undefined."""
        scale = 1.0 if self.pixel_spacing_mm is None else float(self.pixel_spacing_mm)
        return self.result.expected_error_px * scale

    @property
    def live(self) -> np.ndarray:
        """(T,) bool: the frames the method predicted (not contrasted)."""
        live = np.zeros(len(self.result.lost), bool)
        live[self.result.live_frames] = True
        return live

    @property
    def confidence(self):
        """The method's :class:`~mrc.summary.MethodSummary` (counts, threshold)."""
        return self.summary.methods[0]

    @property
    def accuracy(self):
        """MD and R of the live frames (phantom only), or None."""
        return self.summary.methods[0].accuracy


@dataclass
class ViewerEventGate:
    """Tells a click on the viewer's timeline from the viewer's own time changes.

    The embedded viewer reports a ``time_update`` when the user clicks its timeline, but
    also when it opens a recording (the cursor is placed) and while it catches up with
    streamed data, sometimes seconds late. A recording streamed into the viewer opens a new
    generation (:meth:`begin`, :meth:`end`). An event is taken as a click only when it
    comes from the recording of the current generation, that recording is no longer
    streaming, the viewer has already reported it once (its first event places the
    cursor), and no other event of it arrived within ``settle_s`` (the viewer catching up
    sends bursts; each event pushes the settling time on).
    """

    settle_s: float = 2.0
    generation: int = 0
    recording_id: str = ""
    streaming: bool = False
    seen: bool = False
    quiet_until: float = 0.0

    def begin(self, recording_id: str) -> int:
        """A new recording streams into the viewer; returns its generation."""
        self.generation += 1
        self.recording_id = recording_id
        self.streaming, self.seen, self.quiet_until = True, False, float("inf")
        return self.generation

    def end(self, generation: int, *, now: float | None = None) -> None:
        """The stream of ``generation`` is complete (an older generation changes nothing)."""
        if generation == self.generation:
            self.streaming = False
            self.quiet_until = (time.monotonic() if now is None else now) + self.settle_s

    def accept(self, recording_id: str | None, *, now: float | None = None) -> str:
        """Why an event of ``recording_id`` is not a click, or "" when it is one."""
        now = time.monotonic() if now is None else now
        if recording_id and self.recording_id and recording_id != self.recording_id:
            return "from an earlier recording"
        if self.streaming:
            self.seen = True
            return "while the recording streams in"
        if not self.seen:
            self.seen = True
            self.quiet_until = max(self.quiet_until, now + self.settle_s)
            return "the viewer opening the recording"
        if now < self.quiet_until:
            self.quiet_until = now + self.settle_s
            return "the viewer catching up"
        return ""


#: The app's roadmap opacity by default: low enough that the vessel under a filled roadmap
#: stays visible (the recordings' own blueprint keeps 0.5).
ROADMAP_OPACITY = 0.3


def _app_layers(*, truth: bool = False) -> Layers:
    return Layers(truth=truth, opacity=ROADMAP_OPACITY)


@dataclass
class ViewSettings:
    """One session's display settings (never an input of a run).

    ``layers``: what the live views show (:class:`mrc_viewer.record.entities.Layers`; the
    app's default roadmap opacity is :data:`ROADMAP_OPACITY`, the true vessels only for a
    phantom, :meth:`for_input`); ``preset`` the window/level preset
    (:data:`mrc_viewer.display.PRESETS`) or ``"custom"`` with ``center`` and ``width`` in
    the sequence's grey levels; ``invert`` white vessels on black; ``layout`` a run's
    layout in the viewer, ``"reading"`` (the live views large) or ``"debugging"`` (every
    series). ``recording_id`` and ``kind`` (``"preview"``, ``"run"``, or ``"welcome"``,
    the page's own text before a load) name the recording the viewer shows.
    """

    layers: Layers = field(default_factory=_app_layers)
    preset: str = "default"
    center: float | None = None
    width: float | None = None
    invert: bool = False
    layout: str = "reading"
    recording_id: str = ""
    kind: str = ""

    @classmethod
    def for_input(cls, *, has_truth: bool) -> ViewSettings:
        """The settings a newly loaded input starts with: the true vessels shown only when
        it has them (a phantom)."""
        return cls(layers=_app_layers(truth=has_truth))


#: The fields of a :class:`Session` that belong to the loaded input: a load replaces every
#: one of them (:meth:`Session.replace_input`), so nothing of the previous input (its
#: vessel response, mask, reference, contrasted frames, flags, recording, view) survives.
INPUT_FIELDS = (
    "seq", "display", "truth", "phase", "cardiac", "cardiac_error", "contrast_frames",
    "reference", "fov_mask", "response", "threshold", "min_size", "mask", "mask_source",
    "mask_undo", "notes", "run", "flags", "cursor", "source", "view", "timeline", "playing",
    "last_error", "review", "prefit",
)


@dataclass
class Session:
    """State of one browser tab.

    The fields of :data:`INPUT_FIELDS` belong to the loaded input; the others to the tab
    (its folder, its event gate, the masks given to the editor, whose late echoes of an
    earlier input must still be recognised, and the counter that names mask-history
    files).
    """

    root: Path
    workdir: Path
    session_id: str = ""
    seq: Any = None
    display: np.ndarray | None = None
    truth: Any = None
    phase: auto.ContrastPhase | None = None
    cardiac: CardiacPhase | None = None  # of the loaded sequence (mode auto)
    cardiac_error: str = ""  # why it could not be estimated ("" when it was)
    contrast_frames: tuple[int, ...] = ()
    reference: int = 0
    fov_mask: np.ndarray | None = None
    response: auto.VesselResponse | None = None
    threshold: float | None = None
    min_size: int = 100
    mask: np.ndarray | None = None
    mask_source: str = ""
    mask_edits: int = 0
    mask_undo: list = field(default_factory=list)  # (mask, source) before each change
    editor_sent: list[bytes] = field(default_factory=list)  # masks given to the editor
    notes: list[str] = field(default_factory=list)
    run: RunOutcome | None = None
    flags: set[int] = field(default_factory=set)
    running: bool = False
    playing: bool = False
    timeline: str = "frame"
    gate: ViewerEventGate = field(default_factory=ViewerEventGate)
    cursor: int | None = None  # the frame under the viewer's time cursor (never an input)
    source: str = ""  # what the sequence was loaded from (a path, or a dicomweb: address)
    pacs_rows: dict[str, str] = field(default_factory=dict)  # listed series: label -> spec
    view: ViewSettings = field(default_factory=ViewSettings)  # display only
    review: dict[str, Any] = field(default_factory=dict)  # grade, comment as last saved
    reviewer: str = ""  # the name last saved (kept across inputs)
    alarm: AlarmSettings = field(default_factory=AlarmSettings)  # the next run's (kept)
    run_settings: RunSettings = field(default_factory=RunSettings)  # the Run button's (kept)
    prefit: Any = None  # the background fit of this input (mrc_viewer.app.prefit.FitJob)
    preview_due: bool = False  # a load succeeded: the viewer gets its preview next
    last_error: str = ""
    last_used: float = field(default_factory=time.time)
    closed: str = ""  # why the session was closed ("" while it is open)

    @property
    def loaded(self) -> bool:
        return self.seq is not None

    @property
    def n_frames(self) -> int:
        return 0 if self.seq is None else int(self.seq.frames.shape[0])

    @property
    def has_dicom_source(self) -> bool:
        """The input was DICOM (a file, a folder, a PACS series): a DICOM export can
        reference its frames."""
        if self.seq is None:
            return False
        meta = self.seq.metadata or {}
        return self.source.startswith("dicomweb:") or "SOPClassName" in meta or (
            "Modality" in meta)

    @property
    def mask_path(self) -> Path:
        return self.workdir / "mask.png"

    @property
    def downloads(self) -> Path:
        """This session's files for the browser (inside Gradio's upload folder)."""
        return self.root / SESSIONS_DIR / GRADIO_DIR / f"mrc-{self.session_id}"

    def replace_input(self, **values: Any) -> None:
        """Make ``values`` the loaded input: every field of :data:`INPUT_FIELDS` not given
        goes back to its default, so nothing of the previous input is left.

        A field outside :data:`INPUT_FIELDS` is refused (``TypeError``): the tab's own
        state is not an input's.
        """
        unknown = set(values) - set(INPUT_FIELDS)
        if unknown:
            raise TypeError(f"replace_input: not input fields: {sorted(unknown)}")
        defaults = {f.name: f for f in fields(self) if f.name in INPUT_FIELDS}
        for name, spec in defaults.items():
            if name in values:
                value = values[name]
            elif spec.default_factory is not MISSING:
                value = spec.default_factory()
            else:
                value = spec.default
            setattr(self, name, value)

    def input_state(self) -> dict[str, Any]:
        """The loaded input's fields (:data:`INPUT_FIELDS`), to put back with
        :meth:`replace_input` when a load fails."""
        return {name: getattr(self, name) for name in INPUT_FIELDS}

    def show(self, recording_id: str, kind: str) -> None:
        """The viewer now shows ``recording_id`` (a ``"preview"`` or a ``"run"``)."""
        self.view.recording_id, self.view.kind = recording_id, kind

    def touch(self) -> None:
        """Mark the session used now (idle expiry counts from here)."""
        self.last_used = time.time()

    def require_loaded(self) -> None:
        if self.closed:
            raise InputError(f"this session was closed ({self.closed}): load the sequence "
                             "again to start a new one")
        if self.seq is None:
            raise InputError("no sequence loaded: load a file, a folder or the demo first")

    def status(self) -> str:
        """A short markdown description of the session."""
        if self.seq is None:
            return "No sequence loaded."
        t, h, w = self.seq.frames.shape
        fps = self.fps
        cf = self.contrast_frames
        lines = [
            f"**{self.seq.name}**: {t} frames of {w}x{h}"
            + (f" at {fps:.1f} frames/s" if fps else " (frame rate unknown)"),
            f"contrasted (training) frames {cf[0]}-{cf[-1]}; reference frame {self.reference}"
            if cf else "no contrasted frames",
        ]
        lines.extend(f"chosen: {note}" for note in self.notes)
        if self.phase is not None:
            lines.append(_score_line(self.phase, cf))
        lines.extend(self.cardiac_notes(markdown=True))
        if self.mask is not None:
            lines.append(f"vessel mask: {int(self.mask.sum())} pixels ({self.mask_source}), "
                         f"{self.mask.mean():.1%} of the image")
            warning = auto.mask_area_note(self.mask, self.fov_mask)
            if warning:
                lines.append(f"**warning:** {warning}")
        return "  \n".join(lines)

    def cardiac_notes(self, *, markdown: bool = False) -> list[str]:
        """The cardiac phase's note and, when the contrasted frames leave part of the heart
        cycle without a roadmap, the warning (:func:`mrc.cardiac.cycle_note`)."""
        if self.cardiac is None:
            return [self.cardiac_error] if self.cardiac_error else []
        notes = [self.cardiac.note]
        gap = cycle_note(self.cardiac, self.contrast_frames) if self.contrast_frames else ""
        if gap:
            notes.append(f"{'**warning:**' if markdown else 'warning:'} {gap}")
        return notes

    @property
    def fps(self) -> float | None:
        ft = None if self.seq is None else self.seq.frame_time_ms
        if ft is None:
            return None
        ft = float(np.median(ft)) if isinstance(ft, np.ndarray) else float(ft)
        return 1000.0 / ft if ft > 0 else None


def _score_line(phase: auto.ContrastPhase, chosen: tuple[int, ...]) -> str:
    """The per-frame contrast score as a one-line sparkline, chosen frames marked."""
    bars = " ▁▂▃▄▅▆▇█"
    score = np.asarray(phase.energy, float)
    top = float(score.max()) or 1.0
    chosen_set = set(chosen)
    spark = "".join(bars[min(8, int(8 * v / top + 0.5))] for v in score)
    marks = "".join("^" if i in chosen_set else "·" for i in range(score.size))
    return (f"contrast score per frame (why these frames; threshold {phase.threshold:.3g}):"
            f"  \n`{spark}`  \n`{marks}`")


def new_session(root: str | os.PathLike) -> Session:
    """A fresh session with its own working folder ``root/mrc-sessions/<id>/``.

    ``id`` is 32 random hex digits (``uuid4``): the folder name cannot be guessed from
    another session.
    """
    root = Path(root).resolve()
    session_id = uuid.uuid4().hex
    workdir = root / SESSIONS_DIR / session_id
    workdir.mkdir(parents=True)
    return Session(root=root, workdir=workdir, session_id=session_id)


def recording_name(seq_name: str, method: str) -> str:
    return re.sub(r"[^A-Za-z0-9._+-]+", "_", f"{seq_name}-{method}")


_ABS_PATH = re.compile(r"(?<![\w.~])/[^\s:'\"]+")


def describe_error(exc: BaseException) -> str:
    """One line for the page: the MRCError message, or the exception's type and text.

    No server path reaches the page: an absolute path is shown by its last part (the
    file or folder name the user knows).
    """
    text = str(exc) if isinstance(exc, MRCError) else (
        f"unexpected error ({type(exc).__name__}: {exc}); see the app's terminal")
    return _ABS_PATH.sub(lambda m: Path(m[0]).name or m[0], text)

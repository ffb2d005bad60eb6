"""Prepare a study's cases: every method on every case, once, through the run loop.

Each case is opened once (:func:`mrc.sources.open_sequence`), its reference, contrasted
frames and mask chosen once for all methods (:func:`mrc.inputs.resolve_run_inputs`: the
phantom folder's own, else automatic; the mask saved beside the runs), and every pending
method run on it by :func:`mrc.run.run_sequence`; each run is saved as ``OUT.npz``
(:func:`mrc.io.runs.save_run`) under ``runs/<case>/<random name>.npz`` (the file name
says nothing of the method) and its rendition marked ``ok``; a method that refuses the
run, or a case that fails to load, is marked ``refused`` or ``failed`` with its one-line
message, and preparing again retries only those (``retry_failed``). The reader's page
draws the roadmaps of these files on the case's frames (``mrc_viewer.study``), so that no
recording names a method on a reader's screen. For a large study, ``mrc batch`` makes
the run files on a Dask cluster and ``mrc study add --batch`` takes them as they are.
"""

from __future__ import annotations

import secrets
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

from mrc.errors import MRCError, UnsupportedMethodError
from mrc.frames import safe_name
from mrc.inputs import resolve_run_inputs, save_mask
from mrc.io.runs import save_run
from mrc.methods import AUTO_METHOD, resolve_method
from mrc.run import run_sequence
from mrc.study.store import Study

__all__ = ["RUNS_DIR", "PrepareResult", "prepare_study"]

RUNS_DIR = "runs"


@dataclass(frozen=True)
class PrepareResult:
    """Renditions made now (``ok``), refused by their method, failed; cases opened."""

    ok: int
    refused: int
    failed: int
    cases: int


def _case_groups(study: Study, retry_failed: bool) -> dict[str, list[dict]]:
    wanted = ("pending", "failed", "refused") if retry_failed else ("pending",)
    groups: dict[str, list[dict]] = {}
    for r in study.renditions():
        if r["status"] in wanted:
            groups.setdefault(r["case"], []).append(r)
    return groups


def prepare_study(study: Study, *, config=None, retry_failed: bool = False,
                  on_line: Callable[[str], None] | None = None) -> PrepareResult:
    """Run every pending (case, method) of ``study``; see the module docstring."""
    say = on_line or (lambda _line: None)
    ok = refused = failed = 0
    groups = _case_groups(study, retry_failed)
    for case, todo in groups.items():
        folder = Path(RUNS_DIR) / safe_name(case)
        try:
            from mrc.sources import open_sequence

            seq = open_sequence(todo[0]["source"], pixel_mm=todo[0]["pixel_mm"])
            methods = {r["method"] for r in todo}
            cardiac = "auto" if methods & {AUTO_METHOD, "gated"} else "off"
            inputs = resolve_run_inputs(seq, cardiac=cardiac)
            (study.folder / folder).mkdir(parents=True, exist_ok=True)
            save_mask(study.folder / folder / "mask.png", inputs.mask)
        except MRCError as exc:
            for r in todo:
                study.set_rendition(r["id"], status="failed", error=str(exc))
            failed += len(todo)
            say(f"{case}: failed: {exc}")
            continue
        for r in todo:
            try:
                method, _why = resolve_method(r["method"], inputs.cardiac)
                run = run_sequence(
                    seq.frames, reference=inputs.reference,
                    contrast_frames=inputs.contrast_frames, mask=inputs.mask, method=method,
                    config=config, fov_mask=inputs.fov_mask,
                    pixel_spacing_mm=seq.pixel_spacing_mm,
                    cardiac_phase=inputs.cardiac_phase)
                rel = folder / f"{secrets.token_hex(8)}.npz"
                save_run(study.folder / rel, run, pixel_spacing_mm=seq.pixel_spacing_mm)
            except UnsupportedMethodError as exc:
                study.set_rendition(r["id"], status="refused", error=str(exc))
                refused += 1
                say(f"{case}: {r['method']}: refused: {exc}")
                continue
            except MRCError as exc:
                study.set_rendition(r["id"], status="failed", error=str(exc))
                failed += 1
                say(f"{case}: {r['method']}: failed: {exc}")
                continue
            study.set_rendition(r["id"], status="ok", run_file=rel.as_posix(),
                                n_frames=int(seq.frames.shape[0]))
            ok += 1
            say(f"{case}: {r['method']}: {len(run.live_frames)} live frames, saved")
    return PrepareResult(ok, refused, failed, len(groups))

"""The ``mrc-viewer`` command: Rerun review recordings of MRC runs, and the app.

``mrc-viewer run INPUT [...]`` records a run (live to a viewer, or to an ``.rrd``);
``mrc-viewer export RUN.npz INPUT --png DIR --mp4 FILE [...]`` writes PNG frames and an MP4
cine of a saved run that open without Rerun (:mod:`mrc_viewer.exports`);
``mrc-viewer`` alone or ``mrc-viewer app [...]`` starts the app (:mod:`mrc_viewer.app`)
(the ``viewer`` and ``app`` extras; without one it says which to install). Every user
mistake ends as one line on stderr, ``mrc-viewer: error: ...``, and exit code 2 for a bad
command line, 1 for a bad input or output (``--save``, ``--png`` and ``--mp4`` are checked
before any work starts), 130 when interrupted.
"""

from __future__ import annotations

import argparse
import logging
import sys
from collections.abc import Sequence as SequenceABC
from pathlib import Path

from mrc import __version__
from mrc._extras import require
from mrc.cli import (
    add_run_args,
    alarm_text,
    bounded,
    confidence_from_args,
    config_from_args,
    inputs_from_args,
    printable_streams,
    report_error,
    run_input_paths,
)
from mrc.errors import InputError, MRCError
from mrc.inputs import truth_beside
from mrc.io.paths import OutputError, display_text
from mrc.methods import AUTO_METHOD, resolve_method

__all__ = ["build_parser", "main"]

PROG = "mrc-viewer"


# argparse types, through the command lines' one range check.
_jpeg_quality = bounded(int, 1, 100, what="a quality")
_opacity = bounded(float, 0.0, 1.0)


def build_parser() -> argparse.ArgumentParser:
    """The ``mrc-viewer`` argument parser."""
    parser = argparse.ArgumentParser(
        prog=PROG, description="Rerun review recordings of MRC runs, and the MRC app"
    )
    rr = require("viewer", "rerun")
    parser.add_argument("-v", "--verbose", action="store_true", help="more output")
    parser.add_argument("--version", action="version", version=f"%(prog)s {__version__}")
    sub = parser.add_subparsers(dest="command")
    p = sub.add_parser(
        "run",
        help="record a run: live to a viewer or to an .rrd file",
        conflict_handler="resolve",  # --method below replaces the single-valued one
        description="Fit, predict every frame and log it all to Rerun. Without --save, "
        "--connect, --serve or --stdout the recording goes to "
        "recordings/<sequence>-<method>-<UTC time>.rrd.",
    )
    add_run_args(p)
    p.add_argument(
        "--method",
        action="append",
        default=None,
        help="auto (default: gated when the run beats with the heart, else mrc), mrc, gated "
        "or a baseline; repeat it or give a comma list (mrc,static) to compare methods side "
        "by side",
    )
    p.add_argument("--jpeg", type=_jpeg_quality, default=None, metavar="Q",
                   help="JPEG-compress the live image at quality Q (default: lossless PNG)")
    p.add_argument("--opacity", type=_opacity, default=0.5, metavar="A",
                   help="opacity of the roadmap overlay in the default layout (default 0.5)")
    p.add_argument("--no-raw", dest="raw_frames", action="store_false",
                   help="leave out the raw frames (full bit depth, /live/raw, lossless, "
                   "hidden by default) that are logged beside the 8-bit display frames")
    rr.script_add_args(p)
    _add_export_parser(sub)
    sub.add_parser("app", help="start the MRC app", add_help=False)
    sub.add_parser("study", help="a reader study: a reader's blinded page, review imports",
                   add_help=False)
    return parser


def _fps(text: str) -> float:
    try:
        f = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected frames per second, got {text!r}") from None
    if not 0.0 < f <= 1000.0:  # also refuses NaN
        raise argparse.ArgumentTypeError(f"expected frames per second in (0, 1000], got {f}")
    return f


def _window(text: str) -> str | tuple[float, float]:
    from mrc_viewer.display import parse_window

    try:
        return parse_window(text)
    except MRCError as exc:
        raise argparse.ArgumentTypeError(str(exc).removeprefix("window: ")) from None


def _add_export_parser(sub) -> None:
    from mrc_viewer.display import PRESETS, STYLES

    p = sub.add_parser(
        "export",
        help="PNG frames and an MP4 cine of a saved run (open without Rerun)",
        description="Draw the roadmaps of RUN.npz (written by 'mrc compensate') on the "
        "frames of INPUT (the sequence it was run on) and write them as PNG frames and/or "
        "an MP4 cine. Low-confidence frames are drawn in violet with a badge; lost frames "
        "show no roadmap and a 'tracking lost' badge.",
    )
    p.add_argument("run", metavar="RUN.npz", help="a run written by 'mrc compensate --out'")
    p.add_argument("input", metavar="INPUT", help="the sequence the run was made from")
    p.add_argument("--png", metavar="DIR", default=None,
                   help="write one PNG per frame into the new folder DIR")
    p.add_argument("--mp4", metavar="FILE", default=None, help="write an MP4 cine (FILE.mp4)")
    p.add_argument("--fps", type=_fps, default=None, metavar="N",
                   help="MP4 frame rate (default: the sequence's, else 15)")
    p.add_argument("--window", type=_window, default="default", metavar="PRESET|C,W",
                   help="display window: " + ", ".join(PRESETS) + " (default: default, as "
                   "the recordings), or CENTER,WIDTH in the frames' grey levels")
    p.add_argument("--invert", action="store_true", help="negative display")
    p.add_argument("--style", choices=STYLES, default="outline",
                   help="roadmap drawn as its outline (default) or filled")
    p.add_argument("--opacity", type=_opacity, default=0.5, metavar="A",
                   help="opacity of the roadmap colour (default 0.5)")
    p.add_argument("--frames", default=None, metavar="A-B",
                   help="export only frames A to B (inclusive; default all)")
    p.add_argument("--side-by-side", nargs="+", default=[], metavar="RUN2.npz",
                   help="more runs of the same sequence (other methods), tiled to the right")
    p.add_argument("--overwrite", action="store_true",
                   help="replace an earlier export in --png DIR (a folder of frame_*.png only)")


def _run_app(argv: list[str]) -> int:
    try:
        for module in ("gradio", "gradio_rerun", "rerun"):
            require("app", module)
        app = require("app", "mrc_viewer.app")
    except MRCError as exc:
        return report_error(PROG, exc)
    except ImportError as exc:
        print(f"{PROG}: error: the app cannot start: {exc}", file=sys.stderr)
        return 1
    return int(app.main(argv) or 0)


def _cmd_run(args: argparse.Namespace) -> int:
    rr = require("viewer", "rerun")

    from mrc.sources import open_sequence
    from mrc_viewer.record.recorder import parse_methods, record_run
    from mrc_viewer.record.sinks import (
        APPLICATION_ID,
        check_recording_path,
        default_recording_path,
        file_recording,
    )

    streaming = bool(args.stdout or args.serve or args.connect or args.url)
    reads = run_input_paths(args)
    if args.save and not streaming:  # before any work: a bad --save must not cost a run
        check_recording_path(args.save, inputs=reads, name="--save")
    seq = open_sequence(args.input, pixel_mm=args.pixel_mm)
    config = config_from_args(args)
    methods = parse_methods(args.method or [AUTO_METHOD])
    args.method = methods
    inputs = inputs_from_args(seq, args)
    for note in inputs.notes:
        print(f"{seq.name}: {note}")
    if AUTO_METHOD in methods:
        method, why = resolve_method(AUTO_METHOD, inputs.cardiac)
        print(f"{seq.name}: method {why}")
        methods = list(dict.fromkeys(method if m == AUTO_METHOD else m for m in methods))
    out = None
    if not streaming:  # named after the methods that run (before any fitting)
        out = Path(args.save) if args.save else default_recording_path(seq.name, methods)
        if not args.save:
            check_recording_path(out, inputs=reads, name="the recording", create_parents=True)
    truth = truth_beside(args.input)
    policy = confidence_from_args(args, seq.pixel_spacing_mm)
    run_kwargs = dict(
        confidence=policy if policy is not None else False,
        reference=inputs.reference, contrast_frames=inputs.contrast_frames, mask=inputs.mask,
        fov_mask=inputs.fov_mask, method=methods, config=config, truth=truth,
        jpeg_quality=args.jpeg, opacity=args.opacity, notes=inputs.notes,
        contrast_score=inputs.contrast_score, contrast_threshold=inputs.contrast_threshold,
        cardiac_phase=inputs.cardiac_phase, raw_frames=args.raw_frames,
    )
    name = display_text(f"{seq.name} · {', '.join(methods)}")
    if streaming:
        rec = rr.RecordingStream(APPLICATION_ID)
        if args.stdout:
            rec.stdout()
        elif args.serve:
            rr.serve_web_viewer(open_browser=True, connect_to=rec.serve_grpc())
        else:
            rec.connect_grpc(args.url)
        rec.send_recording_name(name)
        summary = record_run(seq, recording=rec, **run_kwargs)
        rec.flush()
        where = "the viewer"
    else:
        try:
            with file_recording(out, recording_name=name) as rec:
                summary = record_run(seq, recording=rec, **run_kwargs)
        except KeyboardInterrupt:
            from mrc_viewer.record.sinks import partial_path

            print(f"{PROG}: interrupted; partial recording kept at {partial_path(out)}",
                  file=sys.stderr)
            return 130
        where = str(out)
    if not args.stdout:
        print(f"{seq.name}: alarm: {alarm_text(policy, seq.pixel_spacing_mm)}")
        for s in summary.methods:
            print(f"{seq.name}: {s.line()}")
            if s.refresh_advice:
                print(f"{seq.name}: warning: {s.method}: {s.refresh_advice}")
        print(f"{seq.name}: {summary.n_frames} frames recorded at "
              f"{summary.median_loop_ms:.1f} ms/frame (median loop); wrote {where}")
    if args.serve:
        rr.script_teardown(args)
    return 0


def _cmd_export(args: argparse.Namespace) -> int:
    from mrc.frames import parse_frame_range
    from mrc.io.paths import check_output_file, check_output_folder
    from mrc.sources import open_sequence
    from mrc_viewer.exports import export_mp4, export_png_frames, prepare_export

    if args.png is None and args.mp4 is None:
        print(f"{PROG}: error: export: nothing to write; give --png DIR and/or --mp4 FILE",
              file=sys.stderr)
        return 2
    runs = [args.run, *args.side_by_side]
    reads = [*runs, args.input]
    if args.png is not None:  # before any work: a bad output must not cost a load
        check_output_folder(args.png, inputs=reads, name="--png")
    if args.mp4 is not None:
        if Path(args.mp4).suffix.lower() != ".mp4":
            raise OutputError(f"{display_text(args.mp4)}: --mp4: expected a .mp4 file name; "
                              "name it NAME.mp4")
        check_output_file(args.mp4, inputs=reads, name="--mp4")
    seq = open_sequence(args.input)
    frames_range = None
    if args.frames is not None:
        idx = parse_frame_range(args.frames, seq.n_frames, name="--frames")
        if idx != tuple(range(idx[0], idx[-1] + 1)):
            raise InputError(f"--frames: expected one range A-B, got {args.frames!r}")
        frames_range = (idx[0], idx[-1])
    plan = prepare_export(runs, seq, window=args.window, invert=args.invert, style=args.style,
                          opacity=args.opacity, frames_range=frames_range)
    c, w = plan.window
    what = f"{len(plan.indices)} frames, {' | '.join(plan.labels)}, window {c:g},{w:g}"
    if args.png is not None:
        paths = export_png_frames(plan, None, args.png, overwrite=args.overwrite,
                                  name="--png")
        print(f"{seq.name}: wrote {len(paths)} PNG frames ({what}) to {display_text(args.png)}")
    if args.mp4 is not None:
        out = export_mp4(plan, seq, args.mp4, fps=args.fps, name="--mp4")
        print(f"{seq.name}: wrote an MP4 cine ({what}) to {display_text(str(out))}")
    return 0


def main(argv: SequenceABC[str] | None = None) -> int:
    """Entry point of ``mrc-viewer``; returns the exit code."""
    argv = list(sys.argv[1:] if argv is None else argv)
    if argv == ["--version"]:  # without the viewer extra too
        print(f"{PROG} {__version__}")
        return 0
    if not argv or argv[0] == "app":
        return _run_app(argv[1:])
    if argv[0] == "study":  # a reader's page and review imports (mrc_viewer.study.cli)
        from mrc_viewer.study.cli import main as study_main

        return study_main(argv[1:])
    try:
        parser = build_parser()
    except MRCError as exc:  # the viewer extra is not installed
        return report_error(PROG, exc)
    args = parser.parse_args(argv)
    if args.command not in ("run", "export"):
        parser.print_usage(sys.stderr)
        print(f"{PROG}: error: expected a command: run, export, app or study", file=sys.stderr)
        return 2
    printable_streams()
    root = logging.getLogger()
    if not root.handlers:  # like logging.basicConfig, but the level is the handler's: the
        # recording still receives the INFO messages that the terminal does not show
        handler = logging.StreamHandler()
        handler.setFormatter(logging.Formatter(f"{PROG}: %(message)s"))
        handler.setLevel(logging.INFO if args.verbose else logging.WARNING)
        root.addHandler(handler)
    try:
        return _cmd_export(args) if args.command == "export" else _cmd_run(args)
    except (MRCError, OSError, MemoryError) as exc:
        return report_error(PROG, exc)
    except KeyboardInterrupt:
        print(f"{PROG}: interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())

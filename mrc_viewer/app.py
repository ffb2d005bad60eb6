"""The clinician's browser app: load a sequence, pick reference and mask, run MRC, score it.

``mrc-viewer`` (no arguments) or ``mrc-viewer app [INPUT] [--port N] [--host H]
[--no-browser] [--workdir DIR] [--max-upload-mb MB]`` serves a Gradio page on
http://127.0.0.1 only (unless ``--host`` says otherwise) with the Rerun web viewer embedded
(``gradio_rerun``). The callbacks are plain functions of a per-tab
:class:`~mrc_viewer.app_session.Session` (:mod:`mrc_viewer.app_session`); this module only
lays them out and turns their :class:`~mrc.errors.MRCError` into one-line warnings.

Gradio is imported inside :func:`build_app` and :func:`main`, after ``GRADIO_TEMP_DIR`` has
been pointed into the app's working folder, so uploads never land outside it.
"""

import argparse
import logging
import os
import sys
import time
from collections.abc import Sequence
from pathlib import Path

from mrc_viewer import app_session as cb

__all__ = ["build_app", "build_parser", "main"]

log = logging.getLogger("mrc.app")

PROG = "mrc-viewer app"
_CLICK_MODES = ("set the reference frame", "flag 'roadmap off'", "do nothing")
_EVENT_GRACE_S = 2.0


def build_parser() -> argparse.ArgumentParser:
    """Arguments of ``mrc-viewer app``."""
    p = argparse.ArgumentParser(prog=PROG, description="the MRC clinician app (in a browser)")
    p.add_argument("input", nargs="?", default=None,
                   help="sequence to open first (inside the working folder), or 'demo'")
    p.add_argument("--port", type=int, default=7860, help="port (default 7860)")
    p.add_argument("--host", default="127.0.0.1",
                   help="address to serve on (default 127.0.0.1: this machine only)")
    p.add_argument("--no-browser", action="store_true", help="do not open a browser tab")
    p.add_argument("--workdir", default=".",
                   help="the app's working folder: sessions, uploads and recordings/ go "
                   "there, and typed paths must be inside it (default: the current folder)")
    p.add_argument("--max-upload-mb", type=float, default=cb.DEFAULT_MAX_UPLOAD_BYTES / 1024**2,
                   help="largest upload in MiB (default 2048)")
    return p


def _prepare_workdir(root: Path) -> Path:
    root = root.resolve()
    (root / cb.SESSIONS_DIR / ".gradio").mkdir(parents=True, exist_ok=True)
    os.environ["GRADIO_TEMP_DIR"] = str(root / cb.SESSIONS_DIR / ".gradio")
    os.environ.setdefault("GRADIO_ANALYTICS_ENABLED", "False")
    os.environ.setdefault("GRADIO_TELEMETRY_ENABLED", "False")
    return root


def build_app(root: str | os.PathLike = ".", *, max_upload_bytes: int = cb.DEFAULT_MAX_UPLOAD_BYTES,
              initial_input: str | None = None):
    """The Gradio Blocks of the app, serving sessions under ``root``."""
    root = _prepare_workdir(Path(root))
    import gradio as gr
    from gradio_rerun import Rerun
    from gradio_rerun.events import SelectionChange, TimelineChange, TimeUpdate

    methods = cb.available_methods()

    def warn(exc: BaseException) -> str:
        msg = cb.describe_error(exc)
        if not isinstance(exc, cb.MRCError):
            log.exception("app callback failed")
        gr.Warning(msg)
        return f"**Error:** {msg}"

    def session_of(state: cb.Session | None) -> cb.Session:
        return state if state is not None else cb.new_session(root)

    def loaded_updates(s: cb.Session):
        """Values of the controls that depend on the loaded sequence."""
        last = max(s.n_frames - 1, 1)
        resp = s.response
        lo, hi = (float(resp.image.min()), float(resp.image.max())) if resp else (0.0, 1.0)
        return (
            gr.update(maximum=last, value=s.reference),
            gr.update(maximum=last, value=s.contrast_frames[0]),
            gr.update(maximum=last, value=s.contrast_frames[-1]),
            gr.update(minimum=lo, maximum=hi, value=s.threshold if s.threshold is not None
                      else (resp.threshold if resp else 0.5), step=(hi - lo) / 200 or 0.001),
            gr.update(value=s.min_size),
            cb.mask_overlay(s),
            cb.editor_value(s),
            ", ".join(map(str, sorted(s.flags))) or "none",
        )

    n_loaded = 8

    def mask_updates(s: cb.Session, *, editor: bool = True):
        return (cb.mask_overlay(s), cb.editor_value(s) if editor else gr.skip())

    with gr.Blocks(title="MRC: dynamic roadmaps") as demo:
        state = gr.State(None)
        gr.Markdown(
            "## MRC · vascular respiratory motion compensation (dynamic roadmaps)\n"
            "1 load a sequence · 2 check the reference frame and the contrasted frames · "
            "3 check the vessel mask · 4 run · 5 grade it and export. "
            "Served on this machine only; files stay in the app's working folder."
        )
        with gr.Row():
            with gr.Column(scale=2, min_width=420):
                with gr.Tab("1 · Load"):
                    demo_btn = gr.Button("Load the demo phantom", variant="primary",
                                         elem_id="load-demo")
                    upload = gr.File(label="or upload a cine (DICOM, video, PNG/TIFF frames, "
                                     ".npy/.npz; several files = one folder)",
                                     file_count="multiple", elem_id="upload")
                    with gr.Row():
                        path_box = gr.Textbox(label="or a file/folder in the working folder",
                                              placeholder="e.g. data/run1.dcm", scale=4)
                        path_btn = gr.Button("Open", scale=1)
                with gr.Tab("2 · Reference"):
                    ref_slider = gr.Slider(0, 1, step=1, value=0, label="reference frame",
                                           elem_id="ref-slider")
                    with gr.Row():
                        cf_first = gr.Slider(0, 1, step=1, value=0,
                                             label="first contrasted frame")
                        cf_last = gr.Slider(0, 1, step=1, value=1,
                                            label="last contrasted frame")
                    click_mode = gr.Radio(list(_CLICK_MODES), value=_CLICK_MODES[0],
                                          label="a click on the viewer's timeline will",
                                          elem_id="click-mode")
                with gr.Tab("3 · Mask"):
                    with gr.Row():
                        thr = gr.Slider(0, 1, value=0.5, label="threshold (automatic mask)")
                        min_size = gr.Number(value=100, precision=0, minimum=0,
                                             label="minimum component size, pixels")
                    suggest_btn = gr.Button("Suggest the mask again")
                    overlay = gr.Image(label="mask over the reference frame: click a vessel "
                                       "to add or drop it", interactive=False, type="numpy",
                                       elem_id="mask-overlay", height=420)
                    editor = gr.ImageEditor(
                        label="paint (brush) or erase (eraser) the mask; it is saved on "
                        "every stroke", type="numpy", image_mode="RGBA", format="png",
                        sources=(), transforms=(), elem_id="mask-editor",
                        brush=gr.Brush(colors=["#ff3c28"], color_mode="fixed",
                                       default_size=6),
                        eraser=gr.Eraser(default_size=10),
                        layers=gr.LayerOptions(allow_additional_layers=False,
                                               layers=["mask"]),
                        canvas_size=(512, 512), height=460,
                    )
                    apply_btn = gr.Button("Use the painted mask", elem_id="apply-paint")
                    mask_file = gr.File(label="or upload a mask PNG (nonzero = vessel)",
                                        file_types=[".png", ".tif", ".tiff"])
                with gr.Tab("4 · Run"):
                    method = gr.Dropdown(methods, value="mrc", label="method")
                    preset = gr.Radio(["paper", "robust"], value="paper", label="preset")
                    rho = gr.Slider(0.0, 0.99, value=0.9, step=0.01,
                                    label="rho_th (Pearson threshold, paper 0.9)")
                    with gr.Row():
                        nv = gr.Number(value=300, precision=0, minimum=1,
                                       label="vascular corners (paper 300)")
                        nn = gr.Number(value=500, precision=0, minimum=1,
                                       label="non-vascular corners (paper 500)")
                    gof = gr.Checkbox(value=True, label="Gaussian outlier filter (paper: on)")
                    run_btn = gr.Button("Run", variant="primary", elem_id="run")
                    summary = gr.Markdown("No run yet.", elem_id="run-summary")
                with gr.Tab("5 · Score & export"):
                    reviewer = gr.Textbox(label="reviewer", elem_id="reviewer")
                    grade = gr.Slider(0, 5, step=0.5, value=3, label="grade 0-5 (Table III)",
                                      elem_id="grade")
                    comment = gr.Textbox(label="comment (optional)", lines=2)
                    flags_box = gr.Textbox(label="frames flagged 'roadmap off' (choose "
                                           "\"flag\" in tab 2, click the timeline)",
                                           value="none", interactive=False,
                                           elem_id="flags")
                    save_btn = gr.Button("Save the review", elem_id="save-review")
                    export_btn = gr.Button("Export recording, mask and review",
                                           elem_id="export")
                    exported = gr.File(label="exported files", file_count="multiple",
                                       interactive=False, elem_id="exported")
            with gr.Column(scale=3):
                viewer = Rerun(streaming=True, height=760, elem_id="viewer",
                               panel_states={"blueprint": "collapsed",
                                             "selection": "collapsed", "time": "expanded"})
                status = gr.Markdown("No sequence loaded.", elem_id="status")

        loaded_outputs = [ref_slider, cf_first, cf_last, thr, min_size, overlay, editor,
                          flags_box]

        # ------------------------------------------------------------ load

        def finish_load(s: cb.Session, load):
            try:
                text = load()
            except Exception as exc:  # the loader's one-line message, never a traceback
                return (s, warn(exc), *[gr.skip()] * n_loaded)
            return (s, text, *loaded_updates(s))

        def on_demo(state, progress=gr.Progress()):
            s = session_of(state)
            return finish_load(s, lambda: cb.load_demo(s, progress=progress))

        def on_upload(state, files, progress=gr.Progress()):
            s = session_of(state)
            if not files:
                return (s, gr.skip(), *[gr.skip()] * n_loaded)
            paths = [getattr(f, "name", f) for f in files]
            return finish_load(s, lambda: cb.load_uploads(
                s, paths, max_bytes=max_upload_bytes, progress=progress))

        def on_path(state, text, progress=gr.Progress()):
            s = session_of(state)

            def load():
                if (text or "").strip() == "demo":
                    return cb.load_demo(s, progress=progress)
                return cb.load_input(s, cb.resolve_user_path(root, text), progress=progress)

            return finish_load(s, load)

        def stream_preview(state):
            if state is None or not state.loaded:
                return
            state.ignore_events_until = float("inf")
            try:
                yield from cb.preview_recording(state)
            finally:
                state.ignore_events_until = time.monotonic() + _EVENT_GRACE_S

        common = dict(outputs=[state, status, *loaded_outputs])
        demo_btn.click(on_demo, [state], **common).then(stream_preview, [state], [viewer])
        upload.upload(on_upload, [state, upload], **common).then(stream_preview, [state],
                                                                  [viewer])
        path_btn.click(on_path, [state, path_box], **common).then(stream_preview, [state],
                                                                   [viewer])
        path_box.submit(on_path, [state, path_box], **common).then(stream_preview, [state],
                                                                   [viewer])

        # ------------------------------------------------------------ reference

        def on_reference(state, frame):
            s = session_of(state)
            if not s.loaded or int(frame) == s.reference:
                return (s, gr.skip(), gr.skip(), gr.skip(), gr.skip())
            try:
                text = cb.set_reference(s, frame)
            except Exception as exc:
                return (s, warn(exc), gr.update(value=s.reference), gr.skip(), gr.skip())
            return (s, text, gr.skip(), *mask_updates(s))

        ref_slider.change(on_reference, [state, ref_slider],
                          [state, status, ref_slider, overlay, editor],
                          trigger_mode="always_last")

        def on_range(state, first, last):
            s = session_of(state)
            if not s.loaded:
                return (s, gr.skip(), gr.skip(), gr.skip(), gr.skip())
            try:
                text = cb.set_contrast_range(s, first, last)
            except Exception as exc:
                return (s, warn(exc), gr.skip(), gr.skip(), gr.skip())
            return (s, text, gr.update(value=s.reference), *mask_updates(s))

        for sl in (cf_first, cf_last):
            sl.change(on_range, [state, cf_first, cf_last],
                      [state, status, ref_slider, overlay, editor], trigger_mode="always_last")

        def on_time(state, mode, evt: TimeUpdate):
            s = session_of(state)
            log.debug("viewer time_update %s (mode %s)", evt.payload.time, mode)
            skip = (s, gr.skip(), gr.skip(), gr.skip(), gr.skip(), gr.skip())
            t = float(evt.payload.time)
            # playback moves the time in fractions of a frame; a click lands on a frame
            if (not s.loaded or s.running or (s.playing and t != round(t))
                    or time.monotonic() < s.ignore_events_until):
                return skip
            frame = cb.frame_of_time(s, evt.payload.time)
            try:
                if mode == _CLICK_MODES[1]:
                    flags = cb.toggle_flag(s, frame)
                    return (s, f"frame {frame} {'flagged' if frame in s.flags else 'unflagged'}"
                            " 'roadmap off'", gr.skip(), ", ".join(map(str, flags)) or "none",
                            gr.skip(), gr.skip())
                if mode != _CLICK_MODES[0] or frame == s.reference:
                    return skip
                if frame not in s.contrast_frames:
                    return (s, f"frame {frame} is not a contrasted frame "
                            f"({s.contrast_frames[0]}-{s.contrast_frames[-1]}): the reference "
                            "is unchanged", gr.skip(), gr.skip(), gr.skip(), gr.skip())
                text = cb.set_reference(s, frame)
            except Exception as exc:
                return (s, warn(exc), gr.skip(), gr.skip(), gr.skip(), gr.skip())
            return (s, text, gr.update(value=s.reference), gr.skip(), *mask_updates(s))

        viewer.time_update(on_time, [state, click_mode],
                           [state, status, ref_slider, flags_box, overlay, editor],
                           trigger_mode="always_last")

        def on_timeline(state, evt: TimelineChange):
            s = session_of(state)
            s.timeline = evt.payload.timeline
            return s

        viewer.timeline_change(on_timeline, [state], [state], trigger_mode="always_last")

        def on_play(state):
            s = session_of(state)
            s.playing = True
            return s

        def on_pause(state):
            s = session_of(state)
            s.playing = False
            return s

        viewer.play(on_play, [state], [state], trigger_mode="always_last")
        viewer.pause(on_pause, [state], [state], trigger_mode="always_last")

        # ------------------------------------------------------------ mask

        def mask_call(state, fn, *, editor_too: bool = True):
            s = session_of(state)
            try:
                text = fn(s)
            except Exception as exc:
                return (s, warn(exc), gr.skip(), gr.skip())
            return (s, text, *mask_updates(s, editor=editor_too))

        mask_outputs = [state, status, overlay, editor]
        suggest_btn.click(lambda st, t, m: mask_call(st, lambda s: cb.suggest_mask(
            s, threshold=t, min_size=m)), [state, thr, min_size], mask_outputs)
        thr.release(lambda st, t, m: mask_call(st, lambda s: cb.suggest_mask(
            s, threshold=t, min_size=m)), [state, thr, min_size], mask_outputs,
            trigger_mode="always_last")
        min_size.submit(lambda st, t, m: mask_call(st, lambda s: cb.suggest_mask(
            s, threshold=t, min_size=m)), [state, thr, min_size], mask_outputs)

        def on_overlay_click(state, evt: gr.SelectData):
            x, y = evt.index[0], evt.index[1]
            return mask_call(state, lambda s: cb.toggle_component(s, x, y))

        overlay.select(on_overlay_click, [state], mask_outputs)

        def on_viewer_select(state, evt: SelectionChange):
            s = session_of(state)
            for item in evt.payload.items:
                path = getattr(item, "entity_path", "") or ""
                pos = getattr(item, "position", None)
                if path.startswith("/reference") and pos is not None and not s.running:
                    return mask_call(s, lambda ss, p=pos: cb.toggle_component(ss, p[0], p[1]))
            return (s, gr.skip(), gr.skip(), gr.skip())

        viewer.selection_change(on_viewer_select, [state], mask_outputs,
                                trigger_mode="always_last")

        def on_paint(state, value, force=False):
            # the editor is not an output here: updating it would reload its layer and lose
            # strokes made while the event runs
            return mask_call(state, lambda s: cb.apply_painting(s, value, force=force))[:3]

        paint_outputs = [state, status, overlay]
        editor.input(on_paint, [state, editor], paint_outputs, trigger_mode="always_last",
                     show_progress="hidden")
        apply_btn.click(lambda st, v: on_paint(st, v, True), [state, editor], paint_outputs)
        mask_file.upload(lambda st, f: mask_call(st, lambda s: cb.upload_mask(
            s, getattr(f, "name", f))), [state, mask_file], mask_outputs)

        # ------------------------------------------------------------ run

        def on_run(state, m, pre, r, a, b, g, progress=gr.Progress()):
            s = session_of(state)
            s.last_error = ""
            try:
                cfg = cb.build_config(pre, rho_th=r, vascular_corners=a,
                                      nonvascular_corners=b, gof=g)
                s.ignore_events_until = float("inf")
                yield from cb.run_live(s, m or "mrc", cfg, on_progress=lambda i, n: progress(
                    i / n, desc=f"frame {i}/{n}"))
            except Exception as exc:
                s.last_error = warn(exc)
            finally:
                s.ignore_events_until = time.monotonic() + _EVENT_GRACE_S

        def after_run(state):
            s = session_of(state)
            if getattr(s, "last_error", ""):
                return s, s.last_error, gr.skip()
            if s.run is None:
                return s, gr.skip(), gr.skip()
            return (s, f"recorded {s.run.recording.name} ({s.run.n_bytes / 1e6:.1f} MB)",
                    cb.run_summary(s))

        run_btn.click(on_run, [state, method, preset, rho, nv, nn, gof], [viewer]).then(
            after_run, [state], [state, status, summary])

        def on_preset(p):
            cfg = cb.build_config(p)
            return cfg.rho_th, cfg.max_vascular_corners, cfg.max_nonvascular_corners, cfg.gof

        preset.change(on_preset, [preset], [rho, nv, nn, gof])

        # ------------------------------------------------------------ review

        def on_save(state, who, g, text):
            s = session_of(state)
            try:
                js, cs = cb.save_session_review(s, who, g, text)
            except Exception as exc:
                return s, warn(exc)
            return s, f"review saved: {js.name} and {cs.name}"

        save_btn.click(on_save, [state, reviewer, grade, comment], [state, status])

        def on_export(state, who):
            s = session_of(state)
            try:
                files = cb.export_session(s, who)
            except Exception as exc:
                return s, warn(exc), gr.skip()
            return (s, "exported to recordings/: " + ", ".join(f.name for f in files),
                    [str(f) for f in files])

        export_btn.click(on_export, [state, reviewer], [state, status, exported])

        if initial_input:
            def on_start(state, progress=gr.Progress()):
                return on_path(state, initial_input, progress)

            demo.load(on_start, [state], **common).then(stream_preview, [state], [viewer])

    demo.mrc_root = root
    return demo


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point of ``mrc-viewer app``; returns the exit code."""
    args = build_parser().parse_args(list(sys.argv[1:] if argv is None else argv))
    if not 0 < args.port < 65536:
        print(f"{PROG}: error: --port: expected 1..65535, got {args.port}", file=sys.stderr)
        return 2
    root = Path(args.workdir)
    if not root.is_dir():
        print(f"{PROG}: error: --workdir: {root} is not a folder", file=sys.stderr)
        return 1
    if args.input and args.input != "demo":
        try:
            cb.resolve_user_path(root, args.input)
        except cb.MRCError as exc:
            print(f"{PROG}: error: {exc}", file=sys.stderr)
            return 1
    max_bytes = int(args.max_upload_mb * 1024**2)
    logging.basicConfig(level=logging.INFO, format=f"{PROG}: %(message)s")
    app = build_app(root, max_upload_bytes=max_bytes, initial_input=args.input)
    app.queue(default_concurrency_limit=2)
    app.launch(server_name=args.host, server_port=args.port, inbrowser=not args.no_browser,
               max_file_size=max_bytes, allowed_paths=[str(app.mrc_root)],
               show_error=False, footer_links=[])
    return 0


if __name__ == "__main__":
    sys.exit(main())

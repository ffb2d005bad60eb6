"""The app's page: its components, how they are wired to the callbacks, :func:`build_app`.

Isolation: the file route serves no folder of the working folder (``allowed_paths`` is
empty); a download is a copy in the session's own folder inside Gradio's upload folder
(``mrc-sessions/.gradio/mrc-<session id>/``), and
:class:`~mrc_viewer.app.uploads.UploadGuard` refuses an upload (size, type, file name)
before Gradio stores a byte of it. Gradio reads ``GRADIO_TEMP_DIR`` when the Blocks and the
server are made, so :func:`build_app` points it into the working folder first.
"""

from __future__ import annotations

import os
from pathlib import Path

import gradio as gr
from gradio_rerun import Rerun

from mrc.config import DEFAULT_PRESET, PRESETS
from mrc.inputs import build_config
from mrc.methods import AUTO_METHOD
from mrc_viewer.app.controller import AppController
from mrc_viewer.app.live import LAYOUTS, available_methods, method_choices
from mrc_viewer.app.prefit import pin_blas_threads, schedule_fit
from mrc_viewer.app.registry import (
    DEFAULT_MAX_RUNS,
    DEFAULT_SESSION_TTL_S,
    RunQueue,
    SessionRegistry,
)
from mrc_viewer.app.session import (
    GRADIO_DIR,
    ROADMAP_OPACITY,
    SESSIONS_DIR,
    AlarmSettings,
    RunSettings,
)
from mrc_viewer.app.summary import next_alarm_line
from mrc_viewer.app.updates import LAYER_CHOICES, LOADED, NO_CURSOR
from mrc_viewer.app.uploads import DEFAULT_MAX_UPLOAD_BYTES, MASK_SUFFIXES, UploadGuard
from mrc_viewer.display import PRESETS as WINDOW_PRESETS

__all__ = ["build_app", "launch_kwargs"]


def _prepare_workdir(root: Path) -> Path:
    root = root.resolve()
    (root / SESSIONS_DIR / GRADIO_DIR).mkdir(parents=True, exist_ok=True)
    os.environ["GRADIO_TEMP_DIR"] = str(root / SESSIONS_DIR / GRADIO_DIR)
    os.environ.setdefault("GRADIO_ANALYTICS_ENABLED", "False")
    os.environ.setdefault("GRADIO_TELEMETRY_ENABLED", "False")
    return root


class _Page(dict):
    """The page's components by name (``page.status`` or ``page["status"]``)."""

    __getattr__ = dict.__getitem__


def _load_tab(page: _Page) -> None:
    with gr.Tab("1 · Load"):
        page["demo_btn"] = gr.Button("Load the demo phantom", variant="primary",
                                     elem_id="load-demo")
        page["upload"] = gr.File(label="or upload a cine (DICOM, video, PNG/TIFF frames, "
                                 ".npy/.npz; a .zip of a folder; several files = one folder)",
                                 file_count="multiple", elem_id="upload")
        with gr.Row():
            page["path_box"] = gr.Textbox(
                label=f"or a file, a folder or a .zip inside the working folder "
                      f"{page.get('workdir', '')} (--workdir)",
                placeholder="e.g. data/run1.dcm, data/run7/ or data/run7.zip", scale=4,
                elem_id="path-box")
            page["path_btn"] = gr.Button("Open", scale=1)
        with gr.Accordion("or open from a PACS (DICOMweb)", open=False):
            page["pacs_url"] = gr.Textbox(page.get("pacs_default", ""),
                                          label="DICOMweb server", elem_id="pacs-url",
                                          placeholder="http://127.0.0.1:8042/dicom-web")
            with gr.Row():
                page["pacs_patient"] = gr.Textbox(label="patient ID (optional)")
                page["pacs_date"] = gr.Textbox(label="study date (YYYYMMDD or a range)")
            page["pacs_search"] = gr.Button("Search", elem_id="pacs-search")
            page["pacs_series"] = gr.Dropdown([], label="series (identifiers hidden)",
                                              elem_id="pacs-series")
            page["pacs_open"] = gr.Button("Open the series", elem_id="pacs-open")


def _reference_tab(page: _Page) -> None:
    with gr.Tab("2 · Reference"):
        page["ref_slider"] = gr.Slider(0, 1, step=1, value=0, label="reference frame",
                                       elem_id="ref-slider")
        with gr.Row():
            page["cf_first"] = gr.Slider(0, 1, step=1, value=0, label="first contrasted frame")
            page["cf_last"] = gr.Slider(0, 1, step=1, value=1, label="last contrasted frame")
        page["use_cursor_btn"] = gr.Button(
            f"Use the frame under the cursor as the reference ({NO_CURSOR})",
            elem_id="use-cursor-reference")
        gr.Markdown("Playing, scrubbing or clicking the viewer's timeline changes nothing: "
                    "it only moves the cursor that this button acts on.")


def _mask_tab(page: _Page) -> None:
    with gr.Tab("3 · Mask"):
        with gr.Row():
            page["thr"] = gr.Slider(0, 1, value=0.5, label="threshold (automatic mask)")
            page["min_size"] = gr.Number(value=100, precision=0, minimum=0,
                                         label="minimum component size, pixels")
        page["suggest_btn"] = gr.Button("Suggest the mask again")
        page["overlay"] = gr.Image(label="mask over the reference frame: click a vessel to "
                                   "add or drop it", interactive=False, type="numpy",
                                   elem_id="mask-overlay", height=420)
        page["editor"] = gr.ImageEditor(
            label="paint (brush) or erase (eraser) the mask; it is saved on every stroke",
            type="numpy", image_mode="RGBA", format="png", sources=(), transforms=(),
            elem_id="mask-editor",
            brush=gr.Brush(colors=["#ff3c28"], color_mode="fixed", default_size=6),
            eraser=gr.Eraser(default_size=10),
            layers=gr.LayerOptions(allow_additional_layers=False, layers=["mask"]),
            canvas_size=(512, 512), height=460,
        )
        with gr.Row():
            page["apply_btn"] = gr.Button("Use the painted mask", elem_id="apply-paint")
            page["undo_btn"] = gr.Button("Undo the last mask change", elem_id="undo-mask")
        page["mask_file"] = gr.File(label="or upload a mask PNG (nonzero = vessel)",
                                    file_types=sorted(MASK_SUFFIXES))


def _run_tab(page: _Page) -> None:
    with gr.Tab("4 · Run"):
        page["method"] = gr.Dropdown(
            method_choices(), value=AUTO_METHOD, label="method", elem_id="method",
            info="automatic: gated (a roadmap library over the heart cycle) when the "
                 "sequence beats with the heart, MRC otherwise; the summary says which and why")
        page["compare"] = gr.CheckboxGroup(
            available_methods(), value=[],
            label="side by side with (same inputs, same timeline; the method above is graded)",
            elem_id="compare")
        page["preset"] = gr.Radio(
            sorted(PRESETS), value=DEFAULT_PRESET, label="preset",
            info="robust: the default (best measured); paper: the method exactly as published",
        )
        page["rho"] = gr.Slider(0.0, 0.99, value=0.9, step=0.01,
                                label="rho_th (Pearson threshold, paper 0.9)")
        with gr.Row():
            page["nv"] = gr.Number(value=300, precision=0, minimum=1,
                                   label="vascular corners (paper 300)")
            page["nn"] = gr.Number(value=500, precision=0, minimum=1,
                                   label="non-vascular corners (paper 500)")
        page["gof"] = gr.Checkbox(value=True, label="Gaussian outlier filter (paper: on)")
        with gr.Group():
            gr.Markdown("**Low-confidence alarm**: a frame is flagged when its error is above "
                        "X with probability p or more, and the flag holds for the next frames")
            with gr.Row():
                page["threshold_mm"] = gr.Number(
                    value=None, minimum=0, step=0.1, elem_id="confidence-threshold",
                    label="X, mm (empty or 0: 1 mm; needs the pixel spacing, else 3 px)")
                page["probability"] = gr.Slider(
                    1, 99, value=round(AlarmSettings().probability * 100), step=1,
                    elem_id="confidence-probability", label="p, %")
                page["hold"] = gr.Number(
                    value=AlarmSettings().hold_frames, precision=0, minimum=0,
                    elem_id="confidence-hold", label="held, frames (0: not held)")
            page["alarm_text"] = gr.Markdown(next_alarm_line(AlarmSettings()), elem_id="alarm-text")
        page["run_btn"] = gr.Button("Run", variant="primary", elem_id="run")
        page["summary"] = gr.Markdown("No run yet.", elem_id="run-summary")


def _review_tab(page: _Page) -> None:
    with gr.Tab("5 · Score & export"):
        page["reviewer"] = gr.Textbox(label="reviewer", elem_id="reviewer")
        page["grade"] = gr.Slider(0, 5, step=0.5, value=3, label="grade 0-5 (Table III)",
                                  elem_id="grade")
        page["comment"] = gr.Textbox(label="comment (optional)", lines=2)
        page["flag_btn"] = gr.Button(f"Flag the frame under the cursor ({NO_CURSOR})",
                                     elem_id="flag-cursor")
        page["flags_box"] = gr.Textbox(label="frames flagged 'roadmap off' (move the viewer's "
                                       "cursor to a frame, press the button above)",
                                       value="none", interactive=False, elem_id="flags")
        page["save_btn"] = gr.Button("Save the review", elem_id="save-review")
        page["export_btn"] = gr.Button("Export recording, mask and review", elem_id="export")
        with gr.Row():
            page["dicom_btn"] = gr.Button("Export DICOM (SEG, burned-in SC, review SR)",
                                          elem_id="export-dicom", visible=False)
            page["stow_box"] = gr.Checkbox(value=False, label="and store them on the PACS "
                                           "(STOW-RS, the server of tab 1)", visible=False)
        page["media_btn"] = gr.Button("Export the overlay as PNG frames and an MP4 cine "
                                      "(window and roadmap style as shown)",
                                      elem_id="export-media")
        page["exported"] = gr.File(label="exported files", file_count="multiple",
                                   interactive=False, elem_id="exported")


_RENDER_CHECK_JS = """
() => {
  let name = "";
  try {
    const gl = document.createElement("canvas").getContext("webgl2")
      || document.createElement("canvas").getContext("webgl");
    if (!gl) { name = "none"; }
    else {
      const ext = gl.getExtension("WEBGL_debug_renderer_info");
      name = ext ? gl.getParameter(ext.UNMASKED_RENDERER_WEBGL) : gl.getParameter(gl.RENDERER);
    }
  } catch (e) { name = "none"; }
  if (name === "none" || /swiftshader|llvmpipe|softpipe|software|basic render/i.test(name)) {
    return "**Note:** this browser renders the viewer in software (" + (name || "no GPU") +
      "): playback runs slower than the acquisition frame rate; the results are the same. " +
      "Turn on hardware acceleration in the browser, or open the exported MP4.";
  }
  return "";
}
"""
"""The page's own check of the browser's renderer (no server round trip)."""


def _viewer_column(page: _Page) -> None:
    page["viewer"] = Rerun(streaming=True, height=760, elem_id="viewer",
                           panel_states={"blueprint": "collapsed", "selection": "collapsed",
                                         "time": "expanded"})
    page["status"] = gr.Markdown("No sequence loaded.", elem_id="status")
    page["render_note"] = gr.Markdown("", elem_id="render-note")
    with gr.Accordion("View: layout, layers, roadmap style, window/level (display only)",
                      open=True):
        page["layout"] = gr.Radio(
            list(LAYOUTS), value="reading", label="layout of a run", elem_id="layout",
            info="reading: the live frame with its roadmap large, the reference and the "
                 "expected error beside it; debugging: every timing, tracking and contrast "
                 "series, the configuration and the log")
        with gr.Row():
            page["layers"] = gr.CheckboxGroup(  # each load sets them (the phantom's truth)
                [label for name, label in LAYER_CHOICES.items() if name != "truth"],
                value=[], label="show", elem_id="layers")
            page["style"] = gr.Radio(["fill", "outline"], value="fill", label="roadmap",
                                     elem_id="roadmap-style")
            page["opacity"] = gr.Slider(0.05, 1.0, value=ROADMAP_OPACITY, step=0.05,
                                        label="roadmap opacity", elem_id="opacity")
        with gr.Row():
            page["window"] = gr.Dropdown([*WINDOW_PRESETS, "custom"],
                                         value="default", label="window/level preset",
                                         elem_id="window-preset")
            page["center"] = gr.Number(value=None, label="centre (custom)", elem_id="w-center")
            page["width"] = gr.Number(value=None, label="width (custom)", elem_id="w-width")
            page["invert"] = gr.Checkbox(value=False, label="invert", elem_id="invert")


_INTRO = ("## MRC · vascular respiratory motion compensation (dynamic roadmaps)\n"
          "1 load a sequence · 2 check the reference frame and the contrasted frames · "
          "3 check the vessel mask · 4 run · 5 grade it and export. "
          "Served on this machine only; files stay in the app's working folder.")


def _layout(page: _Page) -> None:
    gr.Markdown(_INTRO)
    with gr.Row():
        with gr.Column(scale=2, min_width=420):
            _load_tab(page)
            _reference_tab(page)
            _mask_tab(page)
            _run_tab(page)
            _review_tab(page)
        with gr.Column(scale=3):
            _viewer_column(page)


def _learn(state) -> None:
    """The inputs may have settled: the next run's learning starts in the background
    (:func:`mrc_viewer.app.prefit.schedule_fit`; nothing when it already has it)."""
    schedule_fit(state)


def _learn_loaded(state) -> None:
    """A sequence was loaded: its learning starts at once (a load comes alone)."""
    schedule_fit(state, settle_s=0.0)


def _learn_settings(state, method, preset, rho, n_vascular, n_nonvascular, gof,
                    compare) -> None:
    """The run controls changed: what the Run button would run, learnt in the background.
    Values that do not hold (a box being typed in) change nothing: Run reports them."""
    if state is None:
        return
    try:
        config = build_config(preset, rho_th=rho, vascular_corners=n_vascular,
                              nonvascular_corners=n_nonvascular, gof=gof)
    except Exception:
        return
    state.run_settings = RunSettings(method or AUTO_METHOD, config, tuple(compare or ()))
    schedule_fit(state)


#: Chained after every event that may change a run's inputs.
_LEARN = dict(fn=_learn, outputs=None, queue=False, show_progress="hidden")


def _wire_load(p: _Page, ctl: AppController, initial_input: str | None) -> None:
    loaded = dict(outputs=[p.state, p.status, *(p[k] for k in LOADED)])
    preview = dict(fn=ctl.stream_preview, inputs=[p.state], outputs=[p.viewer])
    learn = dict(_LEARN, fn=_learn_loaded, inputs=[p.state])
    p.demo_btn.click(ctl.on_demo, [p.state], **loaded).then(**learn).then(**preview)
    (p.upload.upload(ctl.on_upload, [p.state, p.upload], **loaded)
     .then(lambda: gr.update(value=None), None, [p.upload], queue=False)  # ready for the next
     .then(**learn).then(**preview))
    p.path_btn.click(ctl.on_path, [p.state, p.path_box], **loaded).then(**learn).then(**preview)
    p.path_box.submit(ctl.on_path, [p.state, p.path_box], **loaded).then(**learn).then(
        **preview)
    p.pacs_search.click(ctl.on_pacs_search, [p.state, p.pacs_url, p.pacs_patient, p.pacs_date],
                        [p.state, p.status, p.pacs_series])
    p.pacs_open.click(ctl.on_pacs_open, [p.state, p.pacs_series], **loaded).then(**learn).then(
        **preview)
    p.demo.load(None, None, [p.render_note], js=_RENDER_CHECK_JS)
    attached = (p.demo.load(ctl.on_attach, [p.saved_id],
                            [p.state, p.saved_id, p.status, *(p[k] for k in LOADED)])
                .then(**learn)
                .then(ctl.stream_attached, [p.state], [p.viewer])
                .then(ctl.after_attach, [p.state], [p.status, p.summary]))
    if initial_input:
        start = gr.Textbox(initial_input, visible=False)
        (attached.then(ctl.on_initial, [p.state, start], **loaded).then(**learn)
         .then(ctl.stream_initial, [p.state], [p.viewer]))


def _wire_reference(p: _Page, ctl: AppController) -> None:
    always = dict(trigger_mode="always_last")
    sync = dict(fn=ctl.sync_threshold, inputs=[p.state], outputs=[p.thr, p.min_size])
    learn = dict(_LEARN, inputs=[p.state])
    p.ref_slider.change(ctl.on_reference, [p.state, p.ref_slider],
                        [p.state, p.status, p.ref_slider, p.overlay, p.editor],
                        **always).then(**learn).then(**sync)
    for slider in (p.cf_first, p.cf_last):
        slider.release(ctl.on_range, [p.state, p.cf_first, p.cf_last],
                       [p.state, p.status, p.cf_first, p.cf_last, p.ref_slider, p.overlay,
                        p.editor], **always).then(**learn).then(**sync)
    p.viewer.time_update(ctl.on_time, [p.state],
                         [p.state, p.status, p.use_cursor_btn, p.flag_btn], **always)
    p.use_cursor_btn.click(ctl.on_use_cursor, [p.state],
                           [p.state, p.status, p.ref_slider, p.overlay, p.editor]
                           ).then(**learn).then(**sync)
    p.flag_btn.click(ctl.on_flag_cursor, [p.state], [p.state, p.status, p.flags_box])
    p.viewer.timeline_change(ctl.on_timeline, [p.state], [p.state], **always)
    p.viewer.play(ctl.on_play, [p.state], [p.state], **always)
    p.viewer.pause(ctl.on_pause, [p.state], [p.state], **always)


def _wire_mask(p: _Page, ctl: AppController) -> None:
    mask_out = [p.state, p.status, p.overlay, p.editor]
    suggest = [p.state, p.thr, p.min_size]
    refresh = dict(fn=ctl.stream_mask, inputs=[p.state], outputs=[p.viewer])
    sync = dict(fn=ctl.sync_threshold, inputs=[p.state], outputs=[p.thr, p.min_size])
    learn = dict(_LEARN, inputs=[p.state])
    (p.suggest_btn.click(ctl.on_suggest, suggest, mask_out).then(**learn).then(**sync)
     .then(**refresh))
    p.thr.release(ctl.on_suggest, suggest, mask_out, trigger_mode="always_last").then(
        **learn).then(**refresh)
    p.min_size.submit(ctl.on_suggest, suggest, mask_out).then(**learn).then(**refresh)
    p.overlay.select(ctl.on_overlay_click, [p.state], mask_out).then(**learn).then(**refresh)
    p.viewer.selection_change(ctl.on_viewer_select, [p.state], mask_out,
                              trigger_mode="always_last").then(**learn).then(**refresh)
    paint_out = [p.state, p.status, p.overlay]
    p.editor.input(ctl.on_paint, [p.state, p.editor], paint_out, trigger_mode="always_last",
                   show_progress="hidden").then(**learn).then(**refresh)
    p.apply_btn.click(ctl.on_apply_paint, [p.state, p.editor], paint_out).then(**learn).then(
        **refresh)
    p.mask_file.upload(ctl.on_mask_file, [p.state, p.mask_file], mask_out).then(
        **learn).then(**refresh)
    p.undo_btn.click(ctl.on_undo_mask, [p.state], mask_out).then(**learn).then(**sync).then(
        **refresh)


def _wire_run(p: _Page, ctl: AppController) -> None:
    alarm = [p.threshold_mm, p.probability, p.hold]
    settings = [p.method, p.preset, p.rho, p.nv, p.nn, p.gof, *alarm, p.compare]
    (p.run_btn.click(ctl.on_run_requested, [p.state], [p.state, p.status], queue=False)
     .then(ctl.on_run, [p.state, *settings], [p.viewer], concurrency_limit=ctl.runs.limit,
           concurrency_id="run")
     .then(ctl.after_run, [p.state], [p.state, p.status, p.summary]))
    p.preset.change(ctl.on_preset, [p.preset], [p.rho, p.nv, p.nn, p.gof])
    learn = dict(fn=_learn_settings, inputs=[p.state, *settings[:6], p.compare], outputs=None,
                 queue=False, show_progress="hidden", trigger_mode="always_last")
    for control in (p.method, p.compare, p.preset, p.rho, p.nv, p.nn, p.gof):
        control.change(**learn)
    on_alarm = dict(fn=ctl.on_alarm, inputs=[p.state, *alarm],
                    outputs=[p.state, p.status, *alarm, p.alarm_text],
                    trigger_mode="always_last")
    for box in (p.threshold_mm, p.hold):  # when typed in, not at each keystroke
        box.submit(**on_alarm)
        box.blur(**on_alarm)
    p.probability.release(**on_alarm)


def _wire_view(p: _Page, ctl: AppController) -> None:
    layers = dict(fn=ctl.on_layers, inputs=[p.state, p.layout, p.layers, p.style, p.opacity],
                  outputs=[p.viewer], trigger_mode="always_last")
    for listen in (p.layout.input, p.layers.input, p.style.input, p.opacity.release):
        listen(**layers)
    window = dict(fn=ctl.on_window, inputs=[p.state, p.window, p.center, p.width, p.invert],
                  outputs=[p.viewer], trigger_mode="always_last")
    for listen in (p.window.input, p.invert.input, p.center.submit, p.width.submit):
        listen(**window)


def _wire_review(p: _Page, ctl: AppController) -> None:
    p.save_btn.click(ctl.on_save, [p.state, p.reviewer, p.grade, p.comment],
                     [p.state, p.status])
    p.export_btn.click(ctl.on_export, [p.state, p.reviewer], [p.state, p.status, p.exported])
    p.dicom_btn.click(ctl.on_export_dicom, [p.state, p.reviewer, p.stow_box, p.pacs_url],
                      [p.state, p.status, p.exported])
    p.media_btn.click(ctl.on_export_media, [p.state], [p.state, p.status, p.exported])


def build_app(root: str | os.PathLike = ".", *,
              max_upload_bytes: int = DEFAULT_MAX_UPLOAD_BYTES,
              initial_input: str | None = None,
              session_ttl_s: float = DEFAULT_SESSION_TTL_S,
              max_runs: int = DEFAULT_MAX_RUNS, pacs_url: str = "") -> gr.Blocks:
    """The Gradio Blocks of the app, serving sessions under ``root``.

    ``session_ttl_s``: a session idle this long is closed (folder removed, reviews kept);
    ``max_runs``: runs at once, the others wait in Gradio's queue; ``pacs_url``: the
    DICOMweb server the "Open from PACS" panel shows (default ``MRC_DICOMWEB_URL``). The
    returned Blocks carries ``mrc_root``, ``mrc_controller`` and ``mrc_launch_kwargs`` (what
    :meth:`gradio.Blocks.launch` needs for the isolation: no allowed paths, the upload
    guard, the upload size limit).
    """
    root = _prepare_workdir(Path(root))
    pin_blas_threads()  # the runs and the background fits share the process
    runs = RunQueue(max_runs)
    registry = SessionRegistry(root, ttl_s=session_ttl_s,
                               on_close=lambda s: runs.finished(s.session_id))
    ctl = AppController(root=root, registry=registry, runs=runs,
                        max_upload_bytes=int(max_upload_bytes))
    page = _Page()
    if not pacs_url:
        from mrc.pacs.dicomweb import configured_server

        pacs_url = configured_server() or ""
    ctl.pacs_url = page["pacs_default"] = pacs_url
    page["workdir"] = str(root)  # the path box names the folder it accepts
    # Gradio's cache (uploads, images and files sent to the page) is emptied of files
    # older than the session time-to-live, as often as the sweeper runs
    cache_every = int(max(60.0, min(session_ttl_s / 4, 3600.0)))
    with gr.Blocks(title="MRC: dynamic roadmaps",
                   delete_cache=(cache_every, int(session_ttl_s))) as demo:
        page["demo"] = demo
        page["state"] = gr.State(None, delete_callback=ctl.on_state_deleted)
        page["saved_id"] = gr.BrowserState(None, storage_key="mrc-session")
        _layout(page)
        _wire_load(page, ctl, initial_input)
        _wire_reference(page, ctl)
        _wire_mask(page, ctl)
        _wire_run(page, ctl)
        _wire_view(page, ctl)
        _wire_review(page, ctl)
        demo.unload(ctl.on_unload)
    ctl.blocks = demo
    demo.mrc_root = root
    demo.mrc_controller = ctl
    demo.mrc_launch_kwargs = launch_kwargs(root, int(max_upload_bytes))
    return demo


def launch_kwargs(root: Path, max_upload_bytes: int) -> dict:
    from starlette.middleware import Middleware

    from mrc_viewer._privacy import csp_middleware

    upload_dir = root / SESSIONS_DIR / GRADIO_DIR
    return dict(
        max_file_size=max_upload_bytes, allowed_paths=[], show_error=False, footer_links=[],
        app_kwargs={"middleware": [Middleware(UploadGuard, max_bytes=max_upload_bytes,
                                              upload_dir=upload_dir), csp_middleware()]},
    )

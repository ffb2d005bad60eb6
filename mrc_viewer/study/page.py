"""The reader's page: a Gradio Blocks of its own for one reader of one study.

It shows the reader's current showing (:class:`mrc_viewer.study.reader.ReaderPage`): the
case's frames with the labelled roadmaps side by side, a frame slider, and per roadmap the
grade (0-5 in steps of 0.5), fit for use (yes/no), the frames flagged "roadmap off" (the
button flags or unflags the frame under the slider) and a comment; "Save and next" saves
them all, "Previous" and "Next" move without saving, "First ungraded" goes where the
reader left off (the page opens there too). The page's state (which showing, the
unsaved flags, when the showing was opened) stays on the server; nothing of the key
(labels to methods) or of another reader's grades is ever sent.
"""

from __future__ import annotations

import time
from typing import Any

from mrc_viewer import _privacy

_privacy.disable_analytics()

import gradio as gr  # noqa: E402  (after the analytics switches)

from mrc.errors import MRCError  # noqa: E402
from mrc_viewer.study.reader import GRADE_CHOICES, PanelAnswer, ReaderPage  # noqa: E402

__all__ = ["build_reader_page", "launch_kwargs"]

_PER_PANEL = 6  # outputs per panel: group, title, grade, fit, flags, comment


def _flags_text(flags) -> str:
    return ("Roadmap off at frames: " + ", ".join(str(f) for f in flags)) if flags \
        else "No frame flagged."


def build_reader_page(page: ReaderPage, n_panels: int) -> gr.Blocks:
    """The Blocks of ``page`` with room for ``n_panels`` roadmaps per showing."""

    def view_outputs(index: int, frame: int = 0, note: str = "") -> list[Any]:
        v = page.show(index, frame)
        state = {"index": v.index, "frame": min(frame, v.n_frames - 1),
                 "shown_at": time.monotonic(), "flags": {p.label: list(p.flags)
                                                         for p in v.panels}}
        out: list[Any] = [state, v.header, v.image,
                          gr.update(minimum=0, maximum=v.n_frames - 1, value=state["frame"]),
                          note]
        for k in range(n_panels):
            if k < len(v.panels):
                p = v.panels[k]
                title = f"#### Roadmap {p.label}" + ("" if p.prepared else " (not prepared)")
                out += [gr.update(visible=True), title, gr.update(value=p.grade),
                        gr.update(value=p.fit_for_use), _flags_text(p.flags),
                        gr.update(value=p.comment)]
            else:
                out += [gr.update(visible=False), "", gr.update(value=None),
                        gr.update(value=None), "", gr.update(value="")]
        return out

    def safely(fn):
        def run(*args):
            try:
                return fn(*args)
            except MRCError as exc:  # the page stays as it is, with the message
                return [args[0] if args else {}] + [gr.update()] * 3 + \
                    [f"**Not saved:** {exc}"] + [gr.update()] * (_PER_PANEL * n_panels)
        return run

    with gr.Blocks(title="Reader study", analytics_enabled=False) as demo:
        state = gr.State({})
        header = gr.Markdown()
        image = gr.Image(type="numpy", interactive=False, show_label=False, format="png",
                         buttons=["fullscreen"])
        slider = gr.Slider(0, 1, step=1, value=0, label="Frame")
        status = gr.Markdown()
        panel_parts = []
        with gr.Row():
            for _ in range(n_panels):
                with gr.Column(visible=False) as group:
                    title = gr.Markdown()
                    grade = gr.Radio(list(GRADE_CHOICES), label="Grade (0-5)")
                    fit = gr.Radio(["yes", "no"], label="Fit for use")
                    flag_btn = gr.Button("Flag / unflag this frame (roadmap off)")
                    flags = gr.Markdown()
                    comment = gr.Textbox(label="Comment", lines=2)
                panel_parts.append((group, title, grade, fit, flags, comment, flag_btn))
        with gr.Row():
            prev_btn = gr.Button("Previous")
            save_btn = gr.Button("Save and next", variant="primary")
            next_btn = gr.Button("Next")
            resume_btn = gr.Button("First ungraded")
        outputs = [state, header, image, slider, status]
        for part in panel_parts:
            outputs += list(part[:_PER_PANEL])

        demo.load(safely(lambda: view_outputs(page.resume_index())), None, outputs)

        def go(delta: int):
            return safely(lambda s: view_outputs(int(s.get("index", 1)) + delta))

        prev_btn.click(go(-1), [state], outputs)
        next_btn.click(go(+1), [state], outputs)
        resume_btn.click(safely(lambda _s: view_outputs(page.resume_index())), [state],
                         outputs)

        def on_frame(s: dict, k: float):
            s = {**s, "frame": int(k)}
            return s, page.frame(int(s.get("index", 1)), int(k))

        slider.change(on_frame, [state, slider], [state, image])

        for k, part in enumerate(panel_parts):
            def toggle(s: dict, k: int = k):
                labels = list(s.get("flags", {}))
                if k >= len(labels):
                    return s, gr.update()
                label = labels[k]
                frames = set(s["flags"][label])
                frames ^= {int(s.get("frame", 0))}
                s = {**s, "flags": {**s["flags"], label: sorted(frames)}}
                return s, _flags_text(s["flags"][label])

            part[-1].click(toggle, [state], [state, part[4]])

        answers_in = [state]
        for part in panel_parts:
            answers_in += [part[2], part[3], part[5]]

        def save(s: dict, *values):
            labels = list(s.get("flags", {}))
            answers = [PanelAnswer(label, values[3 * k], values[3 * k + 1],
                                   s["flags"][label], values[3 * k + 2] or "")
                       for k, label in enumerate(labels)]
            page.save(int(s["index"]), answers, shown_at=float(s["shown_at"]))
            index = int(s["index"])
            total = len(page.items())
            note = f"Saved case {index}." + (" That was the last case." if index >= total
                                              else "")
            return view_outputs(min(index + 1, total), 0, note)

        save_btn.click(safely(save), answers_in, outputs)
    return demo


def launch_kwargs() -> dict:
    """:meth:`gradio.Blocks.launch` arguments: no file route to any folder, CSP, no footer."""
    return dict(allowed_paths=[], show_error=False, footer_links=[],
                app_kwargs={"middleware": [_privacy.csp_middleware()]})

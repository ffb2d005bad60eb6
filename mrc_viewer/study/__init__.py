"""The reader-study side of the viewer: each reader's blinded page (docs/STUDY.md).

``reader`` (plain Python: show, navigate, save), ``render`` (a showing's frames with the
labelled roadmaps), ``page`` (the Gradio Blocks), ``cli`` (``mrc-viewer study serve`` and
``import-reviews``). The study itself is :mod:`mrc.study`.
"""

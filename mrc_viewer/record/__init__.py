"""Everything that writes Rerun: MRC runs and the app's previews as recordings.

- :mod:`~mrc_viewer.record.entities`: the entity paths, class ids and run blueprint (the
  contract of ``docs/RECORDINGS.md``);
- :mod:`~mrc_viewer.record.sinks`: where a recording goes (an ``.rrd`` written through a
  partial file, a viewer) and the one blueprint sender;
- :mod:`~mrc_viewer.record.logger`: :class:`~mrc_viewer.record.logger.RecordingLogger`,
  engine results onto entities;
- :mod:`~mrc_viewer.record.documents`: the recording's markdown summary;
- :mod:`~mrc_viewer.record.recorder`: the run loop observed by a logger
  (:func:`~mrc_viewer.record.recorder.record_run`, behind ``mrc-viewer run`` and the app);
- :mod:`~mrc_viewer.record.preview`: the app's recording of a sequence before a run.

Nothing here imports Gradio or the app.
"""

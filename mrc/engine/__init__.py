"""The MRC engine, one module a stage (paper, Sec. II).

:mod:`~mrc.engine.corners` (Shi-Tomasi corners split by the vessel mask),
:mod:`~mrc.engine.tracking` (pyramidal Lucas-Kanade from the reference),
:mod:`~mrc.engine.model` (the motion-related model), :mod:`~mrc.engine.outliers` (the
Gaussian outlier filter), :mod:`~mrc.engine.predict` (per-pair predictions combined),
:mod:`~mrc.engine.warp` (the reference mask mapped onto a live frame) and
:mod:`~mrc.engine.compensator` (the stages put together: :class:`Compensator`).
Shared by every stage and by the baselines: :mod:`~mrc.engine.checks` (the input shape
guards: one place for every shape check, each error naming its parameter) and
:mod:`~mrc.engine.window` (the grey-level window to 8 bits, one for the contrasted and
the live frames).
Pure numpy / OpenCV / scikit-image: nothing here imports rerun.
"""

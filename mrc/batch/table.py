"""The batch's table of results: one row per (run, method), Parquet and CSV.

``results.parquet`` (pyarrow) and ``results.csv`` hold the same rows with the columns of
:data:`COLUMNS`, in the order of the batch's tasks; both are written through a temporary
file and renamed into place, so a reader never sees half a table.

For SQL (DuckDB, Spark, pandas): ``started_at`` and ``finished_at`` are UTC timestamps
(``timestamp[ms, tz=UTC]``; Parquet has no seconds unit), a missing value is a null,
never NaN (so ``avg(md_mean)`` averages the rows that have one), and every field of the
Parquet schema carries its ``description`` and ``unit`` (:data:`UNITS`) as field metadata.

Examples
--------
>>> list(COLUMNS)[:4]
['run', 'method', 'status', 'error']
"""

from __future__ import annotations

import os
from collections.abc import Sequence
from pathlib import Path
from typing import Any

from mrc._extras import require

__all__ = ["COLUMNS", "UNITS", "read_table", "schema", "write_table"]

#: Column name -> (pyarrow type name, description).
COLUMNS: dict[str, tuple[str, str]] = {
    "run": ("string", "run name (path relative to the walked input, or the manifest's)"),
    "method": ("string", "method (mrc.methods.METHODS)"),
    "status": ("string", "ok, refused (the method cannot run on it) or failed"),
    "error": ("string", "one-line reason when not ok"),
    "path": ("string", "the input file or folder"),
    "kind": ("string", "phantom, dicom, dicom-series, video, array, frames, image, ..."),
    "preset": ("string", "configuration preset"),
    "n_frames": ("int64", "frames of the run"),
    "n_live": ("int64", "live (not contrasted) frames"),
    "n_lost": ("int64", "frames without a roadmap (tracking lost), every phase: "
               "n_lost_live + n_lost_contrast"),
    "n_lost_live": ("int64", "live frames without a roadmap"),
    "n_lost_contrast": ("int64", "contrasted (training) frames without a roadmap"),
    "n_low_confidence": ("int64", "frames with a roadmap flagged low-confidence, every "
                         "phase (never a lost one)"),
    "height": ("int64", "frame rows"),
    "width": ("int64", "frame columns"),
    "reference": ("int64", "reference frame"),
    "contrast_frames": ("string", "contrasted frames, A-B ranges"),
    "mask_auto": ("bool", "the vessel mask was segmented automatically"),
    "pixel_spacing_mm": ("float64", "pixel spacing (null: none; MD in px)"),
    "unit": ("string", "unit of MD and the expected error (mm or px)"),
    "truth": ("bool", "the run has a phantom's truth"),
    "scoring": ("string", "what MD and R were scored against (truth, real-run protocol)"),
    "md_mean": ("float64", "mean MD over the scored frames with a roadmap"),
    "md_median": ("float64", "median MD"),
    "r_mean": ("float64", "mean R over the scored frames, lost = 0"),
    "r_median": ("float64", "median R"),
    "expected_error_mean": ("float64", "mean expected error of the live frames (null: none)"),
    "model_fallback": ("string", "the model's fallback tier, if any"),
    "load_s": ("float64", "reading the frames, seconds"),
    "learning_s": ("float64", "the method's learning time, seconds"),
    "ms_per_frame_median": ("float64", "median prediction time of a live frame, ms"),
    "wall_s": ("float64", "the whole task on its worker, seconds"),
    "cpu_s": ("float64", "CPU time of the worker process during the task (all its threads)"),
    "worker": ("string", "host:pid that ran it"),
    "started_at": ("timestamp", "when the task started on its worker, UTC"),
    "finished_at": ("timestamp", "when the task finished, UTC"),
    "out": ("string", "OUT.npz, relative to the results folder"),
    "log": ("string", "the task's log, relative to the results folder"),
    "input_sha256": ("string", "content hash of the input"),
    "config": ("string", "the configuration, JSON"),
    "key": ("string", "the task's content hash (input, options, method, configuration)"),
}


_ROW_UNIT = "the row's unit column (mm, or px without a pixel spacing)"
#: Column name -> unit of its values (columns without one are absent).
UNITS: dict[str, str] = {
    "n_frames": "frames", "n_live": "frames", "n_lost": "frames", "n_lost_live": "frames",
    "n_lost_contrast": "frames", "n_low_confidence": "frames", "height": "px", "width": "px",
    "reference": "frame index",
    "pixel_spacing_mm": "mm", "md_mean": _ROW_UNIT, "md_median": _ROW_UNIT,
    "r_mean": "fraction (0-1)", "r_median": "fraction (0-1)",
    "expected_error_mean": _ROW_UNIT, "load_s": "s", "learning_s": "s",
    "ms_per_frame_median": "ms", "wall_s": "s", "cpu_s": "s", "started_at": "UTC",
    "finished_at": "UTC",
}


def schema():
    """The pyarrow schema of the table: every column nullable, its description and unit
    in the field's metadata (``b"description"``, ``b"unit"``)."""
    pa = require("batch", "pyarrow")

    types = {"string": pa.string(), "int64": pa.int64(), "float64": pa.float64(),
             "bool": pa.bool_(), "timestamp": pa.timestamp("ms", tz="UTC")}
    fields = []
    for name, (t, description) in COLUMNS.items():
        meta = {"description": description}
        if name in UNITS:
            meta["unit"] = UNITS[name]
        fields.append(pa.field(name, types[t], metadata=meta))
    return pa.schema(fields, metadata={
        "description": "mrc batch: one row per (run, method); docs/BATCH.md"})


def _timestamp(value: Any) -> Any:
    import datetime as dt

    if isinstance(value, dt.datetime):
        stamp = value
    else:
        stamp = dt.datetime.fromisoformat(str(value).strip().replace("Z", "+00:00"))
    if stamp.tzinfo is None:  # the batch writes UTC
        stamp = stamp.replace(tzinfo=dt.UTC)
    return stamp.astimezone(dt.UTC)


def _column(rows: Sequence[dict[str, Any]], name: str, kind: str) -> list[Any]:
    out = []
    for row in rows:
        v = row.get(name)
        if v is None or (isinstance(v, float) and v != v) or (
                kind not in ("string", "bool") and isinstance(v, str) and not v.strip()):
            out.append(None)  # NaN is missing: null, which SQL's aggregates skip
        elif kind == "timestamp":
            out.append(_timestamp(v))
        elif kind == "float64":
            f = float(v)
            out.append(f if f == f else None)
        elif kind == "int64":
            out.append(int(v))
        elif kind == "bool":
            out.append(bool(v))
        else:
            out.append(str(v))
    return out


def write_table(rows: Sequence[dict[str, Any]], out_dir: str | os.PathLike) -> list[Path]:
    """Write ``results.parquet`` and ``results.csv`` in ``out_dir`` (atomically).

    Returns
    -------
    list of Path
        The two files.
    """
    pa = require("batch", "pyarrow")
    pacsv = require("batch", "pyarrow.csv")
    pq = require("batch", "pyarrow.parquet")

    from mrc.io.paths import atomic_write

    sch = schema()
    table = pa.table(
        {name: pa.array(_column(rows, name, t), type=sch.field(name).type)
         for name, (t, _) in COLUMNS.items()},
        schema=sch,
    )
    out = Path(out_dir)
    return [
        atomic_write(out / "results.parquet", lambda tmp: pq.write_table(table, tmp),
                     name="--out"),
        atomic_write(out / "results.csv", lambda tmp: pacsv.write_csv(table, tmp),
                     name="--out"),
    ]


def read_table(out_dir: str | os.PathLike):
    """``results.parquet`` of a batch as a pyarrow Table.

    Raises
    ------
    InputError
        No table there (run ``mrc batch`` first) or not a Parquet file.
    """
    pa = require("batch", "pyarrow")
    pq = require("batch", "pyarrow.parquet")

    from mrc.errors import InputError

    path = Path(out_dir) / "results.parquet"
    if not path.is_file():
        raise InputError(f"{path}: no results table; run 'mrc batch ... --out {out_dir}'")
    try:
        return pq.read_table(path)
    except (OSError, pa.ArrowException) as exc:
        raise InputError(f"{path}: not a Parquet table ({exc}); run 'mrc batch' again") from exc

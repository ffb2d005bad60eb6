"""Batch runs over an archive on a Dask cluster (``mrc batch``; docs/BATCH.md).

- :mod:`mrc.batch.discover`: the runs of files, walked folders and manifest CSVs;
- :mod:`mrc.batch.task`: one method on one run, run by a worker from the path, with its
  content-hash key, ``OUT.npz``, log and row;
- :mod:`mrc.batch.cluster`: the Dask client (embedded ``LocalCluster`` or an existing
  scheduler) and streaming of results, generic (the suite runs on it too);
- :mod:`mrc.batch.runner`: ``mrc batch`` itself: one task per (run, method), resume;
- :mod:`mrc.batch.table`: the Parquet/CSV table of results.

Dask and pyarrow are imported only when a batch runs, so ``import mrc.batch`` is cheap.
"""

from __future__ import annotations

from mrc.batch.cluster import open_client, stream
from mrc.batch.discover import RunSpec, discover_runs, read_manifest
from mrc.batch.runner import BatchResult, run_batch
from mrc.batch.table import COLUMNS, read_table, write_table
from mrc.batch.task import BatchTask, run_task

__all__ = [
    "COLUMNS",
    "BatchResult",
    "BatchTask",
    "RunSpec",
    "discover_runs",
    "open_client",
    "read_manifest",
    "read_table",
    "run_batch",
    "run_task",
    "stream",
    "write_table",
]

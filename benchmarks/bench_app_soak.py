"""Soak and load of the clinician app: memory over repeated runs, time to result.

Run on demand (not part of the tests)::

    .venv/bin/python benchmarks/bench_app_soak.py                       # HTTP, 1 tab, 50 runs
    .venv/bin/python benchmarks/bench_app_soak.py --sessions 8 --runs 5  # 8 tabs at once
    .venv/bin/python benchmarks/bench_app_soak.py --mode session --runs 50

``--mode http`` (default) starts ``mrc-viewer app`` in a child process and drives it over
its real HTTP API with ``gradio_client`` (one client per session, as one browser tab):
load the demo, stream its preview, then ``--runs`` times: ask for a run, stream it, read
the summary. The server's resident memory (RSS) is read after every run.
``--mode session`` calls the session functions of :mod:`mrc_viewer.app_session` in this
process (no Gradio): it isolates what the engine, the recorder and rerun keep.

Printed: RSS after each run, the growth per run after ``--warmup`` runs (least-squares
slope of RSS over the run count), p50/p95 of the time from "Run" to the summary, errors.
``--json FILE`` writes the same as JSON.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

import numpy as np
import psutil

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))  # the repository: tests/

from tests._appserver import free_port, stop_process, wait_until_serving
from tests._threads import run_in_threads

RUN_ARGS = ("mrc", "paper", 0.9, 300, 500, True)


def _start_server(workdir: Path, max_runs: int | None) -> tuple[subprocess.Popen, str]:
    port = free_port()
    log = open(workdir / "server.log", "w")  # closed by _stop_server
    cmd = [sys.executable, "-m", "mrc_viewer.cli", "app", "--workdir", str(workdir),
           "--port", str(port), "--no-browser"]
    if max_runs is not None:  # (an app before issue 12 has no --max-runs)
        cmd += ["--max-runs", str(max_runs)]
    proc = subprocess.Popen(cmd, stdout=log, stderr=subprocess.STDOUT, cwd=workdir,
                            env={**os.environ, "PYTHONUNBUFFERED": "1"})
    proc.mrc_log = log
    url = f"http://127.0.0.1:{port}/"
    if not wait_until_serving(url, proc, 120):
        _stop_server(proc)
        raise SystemExit(f"the app did not start; see {workdir / 'server.log'}")
    return proc, url


def _stop_server(proc: subprocess.Popen) -> None:
    stop_process(proc, 20)
    proc.mrc_log.close()


class _Meter:
    """RSS samples of one process, with the run count at each sample."""

    def __init__(self, pid: int) -> None:
        self.proc = psutil.Process(pid)
        self.samples: list[tuple[int, float]] = []
        self.lock = threading.Lock()
        self.runs = 0

    def run_done(self) -> float:
        with self.lock:
            self.runs += 1
            rss = self.proc.memory_info().rss / 2**20
            self.samples.append((self.runs, rss))
            return rss


def _http_session(url: str, n_runs: int, meter: _Meter, times: list, errors: list,
                  label: str, verbose: bool) -> None:
    from gradio_client import Client

    client = Client(url, verbose=False, download_files=False, httpx_kwargs={"timeout": 600})
    try:
        endpoints = client.view_api(return_format="dict", print_info=False)["named_endpoints"]
        client.predict(api_name="/on_demo")
        list(client.submit(api_name="/stream_preview"))
        for i in range(n_runs):
            t0 = time.perf_counter()
            try:
                if "/on_run_requested" in endpoints:  # the busy message (after issue 12)
                    client.predict(api_name="/on_run_requested")
                n_chunks = len(list(client.submit(*RUN_ARGS, api_name="/on_run")))
                result = client.predict(api_name="/after_run")
                summary = str(result[-1])
                if "MD" not in summary:
                    raise RuntimeError(f"no summary after the run: {result!r:.200}")
            except Exception as exc:
                errors.append(f"{label} run {i}: {type(exc).__name__}: {exc}")
                continue
            dt = time.perf_counter() - t0
            times.append(dt)
            rss = meter.run_done()
            if verbose:
                print(f"{label} run {i + 1:3d}: {dt:6.2f} s to result, {n_chunks} chunks, "
                      f"server RSS {rss:7.1f} MiB", flush=True)
    finally:
        client.close()


def soak_http(n_runs: int, n_sessions: int, max_runs: int | None, verbose: bool) -> dict:
    with tempfile.TemporaryDirectory(prefix="mrc-soak-") as tmp:
        proc, url = _start_server(Path(tmp), max_runs)
        try:
            meter = _Meter(proc.pid)
            rss0 = meter.proc.memory_info().rss / 2**20
            times: list[float] = []
            errors: list[str] = []
            t0 = time.perf_counter()
            run_in_threads(_http_session, [
                (url, n_runs, meter, times, errors, f"session {k + 1}", verbose)
                for k in range(n_sessions)])
            wall = time.perf_counter() - t0
            sessions_left = sum(1 for p in (Path(tmp) / "mrc-sessions").iterdir()
                                if not p.name.startswith("."))
        finally:
            _stop_server(proc)
    return dict(rss_start_mib=rss0, samples=meter.samples, times_s=times, errors=errors,
                wall_s=wall, session_folders_after_close=sessions_left)


def soak_session(n_runs: int, n_sessions: int, verbose: bool) -> dict:
    from mrc.inputs import build_config
    from mrc_viewer.app.live import preview_recording, run_live
    from mrc_viewer.app.loading import load_demo
    from mrc_viewer.app.registry import release_session
    from mrc_viewer.app.session import new_session


    meter = _Meter(os.getpid())
    rss0 = meter.proc.memory_info().rss / 2**20
    times: list[float] = []
    errors: list[str] = []

    def one(label: str, root: str) -> None:
        s = new_session(root)
        load_demo(s)
        list(preview_recording(s))
        for i in range(n_runs):
            t0 = time.perf_counter()
            try:
                for _ in run_live(s, "mrc", build_config()):
                    pass
            except Exception as exc:
                errors.append(f"{label} run {i}: {type(exc).__name__}: {exc}")
                continue
            times.append(time.perf_counter() - t0)
            rss = meter.run_done()
            if verbose:
                print(f"{label} run {i + 1:3d}: {times[-1]:6.2f} s, RSS {rss:7.1f} MiB",
                      flush=True)
        release_session(s, "benchmark done")

    with tempfile.TemporaryDirectory(prefix="mrc-soak-") as tmp:
        t0 = time.perf_counter()
        run_in_threads(one, [(f"session {k + 1}", tmp) for k in range(n_sessions)])
        wall = time.perf_counter() - t0
    return dict(rss_start_mib=rss0, samples=meter.samples, times_s=times, errors=errors,
                wall_s=wall)


def summarise(res: dict, warmup: int) -> dict:
    runs = np.array([n for n, _ in res["samples"]], float)
    rss = np.array([r for _, r in res["samples"]], float)
    after = runs > warmup
    slope = float(np.polyfit(runs[after], rss[after], 1)[0]) if after.sum() >= 3 else None
    t = np.asarray(res["times_s"], float)
    return {
        "runs": len(t),
        "errors": len(res["errors"]),
        "rss_start_mib": round(res["rss_start_mib"], 1),
        "rss_after_warmup_mib": round(float(rss[after][0]), 1) if after.any() else None,
        "rss_end_mib": round(float(rss[-1]), 1) if rss.size else None,
        "growth_mib_per_run_after_warmup": None if slope is None else round(slope, 3),
        "time_to_result_p50_s": round(float(np.percentile(t, 50)), 2) if t.size else None,
        "time_to_result_p95_s": round(float(np.percentile(t, 95)), 2) if t.size else None,
        "wall_s": round(res["wall_s"], 1),
    }


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--mode", choices=["http", "session"], default="http")
    p.add_argument("--runs", type=int, default=50, help="runs per session (default 50)")
    p.add_argument("--sessions", type=int, default=1, help="sessions at once (default 1)")
    p.add_argument("--max-runs", type=int, default=None,
                   help="the server's runs at once (http mode; default: the app's, 2)")
    p.add_argument("--warmup", type=int, default=5,
                   help="runs left out of the growth slope (default 5)")
    p.add_argument("--json", type=Path, default=None, help="write the results here")
    p.add_argument("-q", "--quiet", action="store_true", help="no line per run")
    args = p.parse_args(argv)
    if args.mode == "http":
        res = soak_http(args.runs, args.sessions, args.max_runs, not args.quiet)
    else:
        res = soak_session(args.runs, args.sessions, not args.quiet)
    out = {"mode": args.mode, "sessions": args.sessions, "runs_per_session": args.runs,
           "machine": f"{platform.machine()}, {os.cpu_count()} CPUs",
           **summarise(res, args.warmup), "errors_seen": res["errors"][:10],
           "rss_per_run_mib": [round(r, 1) for _, r in res["samples"]]}
    if "session_folders_after_close" in res:
        out["session_folders_after_close"] = res["session_folders_after_close"]
    print(json.dumps({k: v for k, v in out.items() if k != "rss_per_run_mib"}, indent=2))
    if args.json:
        args.json.write_text(json.dumps(out, indent=2))
    return 1 if res["errors"] else 0


if __name__ == "__main__":
    sys.exit(main())

"""The app over real HTTP, against a server the test starts: what a second session can
fetch, what an upload must pass before it is stored, the busy message.

Two sessions are two ``gradio_client.Client`` objects (each has its own session hash, as
a browser tab does); raw requests go through ``urllib``.
"""

from __future__ import annotations

import socket
import urllib.error
import urllib.parse
import urllib.request
import uuid
from pathlib import Path

import pytest

from tests._appserver import running_app

MAX_UPLOAD_MB = 1


@pytest.fixture(scope="module")
def server(tmp_path_factory):
    """``mrc-viewer app --max-runs 1 --max-upload-mb 1``; yields (url, workdir)."""
    workdir = tmp_path_factory.mktemp("apphttp")
    log_path = workdir.parent / f"{workdir.name}-server.log"
    with running_app(
        workdir, log_path, cwd=tmp_path_factory.getbasetemp(), start_timeout_s=90,
        log_tail=True,
        extra_args=["--max-runs", "1", "--max-upload-mb", str(MAX_UPLOAD_MB)],
    ) as url:
        yield url, workdir


@pytest.fixture
def client(server):
    from gradio_client import Client

    clients = []

    def make():
        c = Client(server[0], verbose=False, download_files=False,
                   httpx_kwargs={"timeout": 120})
        clients.append(c)
        return c

    yield make
    for c in clients:
        c.close()


def _get(url: str) -> tuple[int, bytes]:
    try:
        with urllib.request.urlopen(url, timeout=30) as resp:
            return resp.status, resp.read()
    except urllib.error.HTTPError as err:
        with err:
            return err.code, err.read()


def _file_url(base: str, path: str | Path) -> str:
    return f"{base}gradio_api/file={urllib.parse.quote(str(path))}"


def _upload(base: str, parts: list[tuple[str, bytes]]) -> tuple[int, str]:
    """POST files to Gradio's upload route, as the page does (multipart, field "files")."""
    boundary = uuid.uuid4().hex
    body = b""
    for name, data in parts:
        body += (f"--{boundary}\r\nContent-Disposition: form-data; name=\"files\"; "
                 f"filename=\"{name}\"\r\nContent-Type: application/octet-stream\r\n\r\n"
                 ).encode() + data + b"\r\n"
    body += f"--{boundary}--\r\n".encode()
    req = urllib.request.Request(f"{base}gradio_api/upload", data=body, method="POST",
                                 headers={"Content-Type":
                                          f"multipart/form-data; boundary={boundary}"})
    try:
        with urllib.request.urlopen(req, timeout=60) as resp:
            return resp.status, resp.read().decode()
    except urllib.error.HTTPError as err:
        with err:
            return err.code, err.read().decode()


def _gradio_files(workdir: Path) -> set[Path]:
    return {p for p in (workdir / "mrc-sessions" / ".gradio").rglob("*") if p.is_file()}


def test_a_second_session_cannot_fetch_the_first_ones_files(server, client):
    base, workdir = server
    a = client()
    a.predict(api_name="/on_demo")
    session_dirs = [p for p in (workdir / "mrc-sessions").iterdir()
                    if not p.name.startswith(".")]
    assert len(session_dirs) == 1
    mask = session_dirs[0] / "mask.png"
    assert mask.is_file()
    list(a.submit(api_name="/stream_preview"))
    a.predict(api_name="/on_run_requested")
    list(a.submit("mrc", "paper", 0.9, 300, 500, True, api_name="/on_run"))
    status, files = a.predict("dr-a", api_name="/on_export")
    assert status.startswith("exported to recordings/"), status
    rrd = next(f for f in files if f["path"].endswith(".rrd"))
    exported = next((workdir / "recordings").glob("*.rrd"))
    # the page's own link (to Gradio's copy of the session's download) is served
    code, body = _get(rrd["url"])
    assert code == 200 and body == exported.read_bytes()
    # anything else of the working folder is refused, whoever asks
    for path in (mask, exported, next(session_dirs[0].glob("*.rrd")),
                 workdir / "mrc-sessions", workdir):
        code, _ = _get(_file_url(base, path))
        assert code == 403, path
    code, _ = _get(_file_url(base, "/etc/passwd"))
    assert code == 403


@pytest.mark.parametrize(("name", "match"), [
    ("evil\x00.dcm", "NUL byte"),
    ("bell\x07.png", "control character"),
    ("../../escape.png", "is a path"),
    ("notes.txt", "not a type the app reads"),
])
def test_uploads_refused_before_they_are_stored(server, name, match):
    base, workdir = server
    before = _gradio_files(workdir)
    # the first part is large enough to reach Gradio (and its disk) in chunks of its own
    first = b"\x89PNG" + b"1" * 600_000
    code, text = _upload(base, [("first.png", first), (name, b"x" * 500)])
    assert code == 400 and match in text, text
    assert not _gradio_files(workdir) - before  # the first part's stored copy went too


def test_uploads_over_the_limit_refused_before_the_body_is_sent(server):
    base, workdir = server
    before = _gradio_files(workdir)
    host, port = urllib.parse.urlsplit(base).netloc.split(":")
    size = MAX_UPLOAD_MB * 2**20 + 2**21  # over the limit and its header slack
    with socket.create_connection((host, int(port)), timeout=30) as sock:
        sock.sendall((f"POST /gradio_api/upload HTTP/1.1\r\nHost: {host}\r\n"
                      "Content-Type: multipart/form-data; boundary=x\r\n"
                      f"Content-Length: {size}\r\n\r\n").encode())
        reply = b""  # the answer comes before any byte of the body
        while b"over the limit" not in reply and (chunk := sock.recv(65536)):
            reply += chunk
        reply = reply.decode()
    assert reply.startswith("HTTP/1.1 413") and "over the limit" in reply, reply
    assert not _gradio_files(workdir) - before, _gradio_files(workdir) - before
    code, text = _upload(base, [("small.npy", b"0" * 1000)])
    assert code == 200 and "small.npy" in text


def test_nul_in_the_path_box_is_a_clear_message(client):
    status, *_ = client().predict("data/run\x00.dcm", api_name="/on_path")
    assert "NUL byte" in status and "unexpected error" not in status


def test_busy_message_gives_the_position(client):
    a, b = client(), client()
    a.predict(api_name="/on_demo")
    b.predict(api_name="/on_demo")
    first = a.predict(api_name="/on_run_requested")
    second = b.predict(api_name="/on_run_requested")
    assert "Busy" not in str(first)
    assert "position 1 in the queue" in second and "at most 1 at once" in second


def test_finished_viewer_streams_of_a_tab_are_released(tmp_path):
    # Gradio keeps every chunk of every streaming event per tab until the tab closes;
    # the controller drops a tab's finished streams when its next stream starts
    import asyncio

    import gradio as gr
    from gradio.route_utils import MediaStream

    from mrc_viewer.app.controller import AppController
    from mrc_viewer.app.registry import RunQueue, SessionRegistry

    async def build():  # inside a running loop: gradio opens no loop of its own
        return gr.Blocks()

    blocks = asyncio.run(build())
    ctl = AppController(root=tmp_path, registry=SessionRegistry(tmp_path),
                        runs=RunQueue(1), blocks=blocks)
    done, streaming, other = MediaStream(), MediaStream(), MediaStream()
    done.end_stream()
    other.end_stream()
    blocks.pending_streams["tab"] = {"run-1": {7: done}, "run-2": {7: streaming}}
    blocks.pending_streams["other-tab"] = {"run-1": {7: other}}
    assert ctl.release_streams(gr.Request(session_hash="tab")) == 1
    assert blocks.pending_streams["tab"] == {"run-2": {7: streaming}}
    assert blocks.pending_streams["other-tab"] == {"run-1": {7: other}}
    assert ctl.release_streams(None) == 0


def test_a_closed_session_says_so_until_a_load_starts_a_new_one(tmp_path):
    from mrc.errors import InputError
    from mrc_viewer.app.controller import AppController
    from mrc_viewer.app.registry import RunQueue, SessionRegistry

    ctl = AppController(root=tmp_path, registry=SessionRegistry(tmp_path),
                        runs=RunQueue(1))
    s = ctl.session(None)
    ctl.registry.close(s, "idle for more than 60 min")
    assert ctl.session(s) is s  # an action in the old tab: the closed session
    with pytest.raises(InputError, match="session was closed"):
        s.require_loaded()
    fresh = ctl.session(s, reopen=True)  # a load
    assert fresh is not s and not fresh.closed and fresh.workdir.is_dir()

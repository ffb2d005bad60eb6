"""Nothing leaves the machine (mrc_viewer/_privacy.py): the libraries' usage analytics off."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

_CHILD = """
import json, os, sys
import mrc_viewer.record.recorder  # what 'mrc-viewer run' and the app import first
import rerun as rr
rec = rr.RecordingStream("mrc")
rec.save(sys.argv[1])
rec.log("x", rr.Scalars(1.0))
rec.flush()
rec.disconnect()
print(json.dumps({k: os.environ.get(k) for k in
                  ("GRADIO_ANALYTICS_ENABLED", "HF_HUB_DISABLE_TELEMETRY",
                   "FORCE_RERUN_ANALYTICS")}))
"""


def test_a_recording_process_has_the_analytics_off_and_writes_no_analytics(tmp_path):
    home = tmp_path / "home"
    home.mkdir()
    env = {k: v for k, v in os.environ.items()
           if k not in ("XDG_CONFIG_HOME", "XDG_DATA_HOME", "CI")}
    env.update(HOME=str(home), GRADIO_ANALYTICS_ENABLED="True", FORCE_RERUN_ANALYTICS="1")
    done = subprocess.run([sys.executable, "-c", _CHILD, str(tmp_path / "r.rrd")], env=env,
                          capture_output=True, text=True, timeout=120, check=False)
    assert done.returncode == 0, done.stderr
    seen = json.loads(done.stdout.strip().splitlines()[-1])
    assert seen == {"GRADIO_ANALYTICS_ENABLED": "False", "HF_HUB_DISABLE_TELEMETRY": "1",
                    "FORCE_RERUN_ANALYTICS": None}  # so no child process inherits them
    assert (tmp_path / "r.rrd").stat().st_size > 0
    # Rerun's analytics keep their config and pending events under these folders
    assert not list(home.rglob("*rerun*")), list(home.rglob("*"))


def test_disable_analytics_overrides_the_environment():
    from mrc_viewer._privacy import disable_analytics

    env = {"GRADIO_ANALYTICS_ENABLED": "True", "FORCE_RERUN_ANALYTICS": "1", "PATH": "/bin"}
    disable_analytics(env)
    assert env == {"GRADIO_ANALYTICS_ENABLED": "False", "HF_HUB_DISABLE_TELEMETRY": "1",
                   "PATH": "/bin"}


def _client(app):
    from starlette.testclient import TestClient

    return TestClient(app)


def test_every_app_response_limits_the_page_to_its_own_server():
    from starlette.applications import Starlette
    from starlette.responses import PlainTextResponse
    from starlette.routing import Route

    from mrc_viewer._privacy import CONTENT_SECURITY_POLICY, csp_middleware

    def page(request):
        return PlainTextResponse("page")

    def own(request):
        return PlainTextResponse("own", headers={"Content-Security-Policy": "default-src 'none'"})

    app = Starlette(routes=[Route("/", page), Route("/own", own)], middleware=[csp_middleware()])
    with _client(app) as client:
        policy = client.get("/").headers["content-security-policy"]
        assert policy == CONTENT_SECURITY_POLICY
        assert client.get("/own").headers["content-security-policy"] == "default-src 'none'"
    directives = dict(d.strip().split(" ", 1) for d in policy.split(";"))
    allowed = directives["connect-src"].split()
    assert "'self'" in allowed and "http://127.0.0.1:*" in allowed
    assert not [a for a in allowed if "rerun.io" in a or a in ("*", "https:", "http:")]


def test_the_app_server_carries_the_policy(tmp_path):
    pytest.importorskip("gradio", reason="the app extra is not installed")
    from mrc_viewer._privacy import ContentSecurityPolicy
    from mrc_viewer.app.layout import launch_kwargs as _launch_kwargs

    middleware = _launch_kwargs(Path(tmp_path), 1 << 20)["app_kwargs"]["middleware"]
    assert ContentSecurityPolicy in [m.cls for m in middleware]

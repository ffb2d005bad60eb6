"""Nothing leaves the machine: the usage analytics of what the viewer starts, switched off.

Imported before ``rerun`` and ``gradio`` by the modules that start them (recordings, the
app), so the switches are set before either library reads them.

- **Gradio** (the app's server) reports launches unless ``GRADIO_ANALYTICS_ENABLED`` is
  ``False``; the Hugging Face hub client it brings reports unless
  ``HF_HUB_DISABLE_TELEMETRY`` is set. Both are set here, overriding the environment.
- **The Rerun SDK** (rerun-sdk 0.39, in this process) starts no analytics pipeline for what
  MRC does (recordings, streams, gRPC, the web viewer's file server; tested: no analytics
  file is written). ``FORCE_RERUN_ANALYTICS``, which forces Rerun's analytics on, is
  removed from the environment, so no Rerun process started from here inherits it.
- **The Rerun web viewer** (the wasm viewer the app embeds) sends its usage events from
  the browser to ``tel.rerun.io`` and checks for updates; rerun 0.39 has no option to turn
  that off (its web ``AppOptions`` have none). The app's pages therefore carry a
  Content-Security-Policy whose ``connect-src`` admits only the page's own server and the
  loopback (:data:`CONTENT_SECURITY_POLICY`, :func:`csp_middleware`): the browser refuses
  every other connection the page's scripts try.

Not covered: the native ``rerun`` viewer a user starts by hand keeps its own setting
(``rerun analytics disable`` turns it off), and the web viewer page that Rerun itself serves
for ``mrc-viewer run --serve`` cannot carry a policy of ours.
"""

from __future__ import annotations

import os
from collections.abc import MutableMapping
from typing import Any

__all__ = ["CONTENT_SECURITY_POLICY", "ENVIRONMENT", "ContentSecurityPolicy",
           "csp_middleware", "disable_analytics"]

#: Set in the environment, overriding what is there.
ENVIRONMENT: dict[str, str] = {
    "GRADIO_ANALYTICS_ENABLED": "False",
    "HF_HUB_DISABLE_TELEMETRY": "1",
}
#: Removed from the environment (forces Rerun's analytics on).
REMOVED = ("FORCE_RERUN_ANALYTICS",)
_LOOPBACK = ("http://127.0.0.1:*", "http://localhost:*", "http://[::1]:*",
             "ws://127.0.0.1:*", "ws://localhost:*", "ws://[::1]:*")
#: The app pages' policy: scripts may connect to the page's own server and the loopback.
CONTENT_SECURITY_POLICY = "connect-src 'self' blob: data: " + " ".join(_LOOPBACK)


def disable_analytics(environ: MutableMapping[str, str] | None = None) -> None:
    """Set :data:`ENVIRONMENT` and remove :data:`REMOVED` in `environ` (``os.environ``)."""
    env = os.environ if environ is None else environ
    env.update(ENVIRONMENT)
    for name in REMOVED:
        env.pop(name, None)


class ContentSecurityPolicy:
    """ASGI middleware: every HTTP response gets :data:`CONTENT_SECURITY_POLICY`, unless
    it already has a policy."""

    def __init__(self, app: Any, policy: str = CONTENT_SECURITY_POLICY) -> None:
        self.app, self.policy = app, policy.encode("latin-1")

    async def __call__(self, scope, receive, send) -> None:
        if scope.get("type") != "http":
            await self.app(scope, receive, send)
            return

        async def send_with_policy(message) -> None:
            if message.get("type") == "http.response.start":
                headers = list(message.get("headers") or [])
                if not any(k.lower() == b"content-security-policy" for k, _ in headers):
                    headers.append((b"content-security-policy", self.policy))
                message = {**message, "headers": headers}
            await send(message)

        await self.app(scope, receive, send_with_policy)


def csp_middleware():
    """:class:`ContentSecurityPolicy` as a Starlette ``Middleware`` (the app's
    ``app_kwargs``)."""
    from starlette.middleware import Middleware

    return Middleware(ContentSecurityPolicy)


disable_analytics()

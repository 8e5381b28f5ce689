"""The HTTP side of ``qftsynth shape``: one page, its scripts, and the JSON API of
CONTRACT §9, on the standard library's threading HTTP server.

Everything the page needs is served from the installed package: the page and
its script (``qftsynth/shape/static``) and plotly.js from the ``plotly``
package's own copy (``plotly.offline.get_plotlyjs``); nothing is fetched from
the network. The server binds 127.0.0.1 unless another host is asked for, and
when bound to the loopback answers only requests addressed to it (a page of
another site cannot reach it through a rebound host name); a request that a
browser sends from another page (its Origin another site's) is refused.

Routes: ``GET /``, ``GET /static/<file>``, ``GET /api/state``, ``GET /api/chart``,
``PUT /api/design``, ``POST /api/{undo,redo,check,synthesize,band,fit_prefilter,
cancel,save,preview,loop}``. Bad input is answered 400 with ``{"error", "key"}`` and changes
nothing; a change on a stale version, or a second job, 409.

Takes: a :class:`~qftsynth.shape.session.ShapeSession`.  Returns: a running server.
"""

from __future__ import annotations

import gzip
import json
import threading
from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer
from importlib import resources
from typing import Any

from ..errors import SpecError
from ..model.design import jsonable
from ..synthesis.options import SynthOptions
from .export import SAVE_NAME, control_expression, hand_design_toml, write_saved
from .jobs import JOB_KINDS, start_job
from .session import Conflict, ShapeSession

__all__ = ["ShapeServer", "make_server", "LOOPBACK"]

LOOPBACK = ("127.0.0.1", "localhost", "::1")
_MAX_BODY = 1 << 20
_TYPES = {".html": "text/html; charset=utf-8", ".js": "text/javascript; charset=utf-8",
          ".css": "text/css; charset=utf-8", ".png": "image/png"}
_static_cache: dict[str, tuple[bytes, bytes | None]] = {}
_cache_lock = threading.Lock()


def _static(name: str) -> tuple[bytes, bytes | None] | None:
    """A static file's bytes and their gzip, or None; plotly.min.js from plotly."""
    with _cache_lock:
        if name in _static_cache:
            return _static_cache[name]
        if name == "plotly.min.js":
            from plotly.offline import get_plotlyjs

            data = get_plotlyjs().encode("utf-8")
        else:
            files = resources.files("qftsynth.shape") / "static"
            if name not in {p.name for p in files.iterdir()}:
                return None
            data = (files / name).read_bytes()
        packed = gzip.compress(data, 6) if len(data) > 4096 else None
        _static_cache[name] = (data, packed)
        return data, packed


class ShapeServer(ThreadingHTTPServer):
    """A threading HTTP server holding the session and its settings."""

    daemon_threads = True
    allow_reuse_address = True

    def __init__(self, address: tuple[str, int], session: ShapeSession, *,
                 time_limit: float = 120.0, quiet: bool = True,
                 synth_options: SynthOptions | None = None) -> None:
        self.session = session
        self.time_limit = time_limit
        self.synth_options = synth_options
        self.quiet = quiet
        super().__init__(address, _Handler)

    @property
    def url(self) -> str:
        host, port = self.server_address[:2]
        host = f"[{host}]" if ":" in host else host
        return f"http://{host}:{port}/"

    def save(self, payload: dict) -> dict:
        name = payload.get("name", "shape-design")
        if not isinstance(name, str) or not SAVE_NAME.match(name):
            raise SpecError(f"save name {name!r}: use 1 to 60 letters, digits, '-' and '_' "
                            "(the files go into the session's output folder)", key="name")
        s = self.session
        with s.lock:
            design = s.design()
            report = s.last_report if (s.last_check or {}).get("version") == s.version \
                else None
            paths = write_saved(s.out_dir, name, design, report)
            s.saved = {"version": s.version, "files": paths,
                       "hand_design_toml": hand_design_toml(design, name),
                       "python_control": control_expression(design),
                       "certificate_included": report is not None}
            s.autosave()
            return s.state()


def make_server(session: ShapeSession, host: str = "127.0.0.1", port: int = 0, **kwargs
                ) -> ShapeServer:
    """A server for ``session`` on ``host:port`` (0: a free port), not yet serving."""
    return ShapeServer((host, port), session, **kwargs)


def _entry(session: ShapeSession, body: dict) -> int:
    """``{"entry": k}`` of POST /api/fit_prefilter (1-based, default 1): which tracked
    reference's prefilter a multi-loop fit fits; zero-based."""
    n = len(getattr(session.problem, "tracking_loops", (0,))) or 1
    k = body.get("entry", 1)
    if isinstance(k, bool) or not isinstance(k, int) or not 1 <= k <= n:
        raise SpecError(f"expected a prefilter number 1 … {n}, got {k!r}", key="entry")
    return k - 1


class _Handler(BaseHTTPRequestHandler):
    server: ShapeServer
    protocol_version = "HTTP/1.1"

    def log_message(self, format: str, *args: Any) -> None:  # noqa: A002 - stdlib name
        if not self.server.quiet:
            super().log_message(format, *args)

    # -- answers ------------------------------------------------------------
    def _send(self, code: int, body: bytes, ctype: str, packed: bytes | None = None,
              cache: bool = False) -> None:
        gz = packed is not None and "gzip" in self.headers.get("Accept-Encoding", "")
        self.send_response(code)
        self.send_header("Content-Type", ctype)
        self.send_header("Content-Length", str(len(packed if gz else body)))
        if gz:
            self.send_header("Content-Encoding", "gzip")
        self.send_header("Cache-Control", "max-age=3600" if cache else "no-store")
        self.send_header("X-Content-Type-Options", "nosniff")
        self.end_headers()
        self.wfile.write(packed if gz else body)

    def _json(self, code: int, obj: Any) -> None:
        self._send(code, json.dumps(jsonable(obj), allow_nan=False).encode(),
                   "application/json")

    def _error(self, code: int, message: str, key: str | None = None) -> None:
        self._json(code, {"error": message, "key": key})

    def _host_ok(self) -> bool:
        """Bound to the loopback: only requests addressed to it (DNS rebinding); and
        from a browser, only the app's own page: a page of another site that posts
        here (a cross-site request carries its Origin) is refused."""
        host = self.headers.get("Host", "")
        origin = self.headers.get("Origin")
        if origin is not None and origin != f"http://{host}":
            return False
        if self.server.server_address[0] not in ("127.0.0.1", "::1"):
            return True
        name = host.rsplit(":", 1)[0] if not host.startswith("[") else host[1:].split("]")[0]
        return name in LOOPBACK

    def _body(self) -> Any:
        try:
            n = int(self.headers.get("Content-Length") or 0)
        except ValueError:
            raise SpecError("Content-Length is not a number") from None
        if n < 0 or n > _MAX_BODY:
            raise SpecError(f"request body too large ({n} bytes)")
        raw = self.rfile.read(n) if n else b""
        if not raw.strip():
            return {}
        try:
            return json.loads(raw)
        except (json.JSONDecodeError, UnicodeDecodeError, RecursionError) as exc:
            raise SpecError(f"the body is not JSON: {exc}") from None

    # -- methods --------------------------------------------------------------
    def do_GET(self) -> None:  # noqa: N802 - the stdlib's name
        if not self._host_ok():
            return self._error(403, "not this app's address (Host) or page (Origin)")
        path = self.path.split("?", 1)[0]
        s = self.server.session
        if path == "/api/state":
            return self._json(200, s.state())
        if path == "/api/chart":
            return self._json(200, s.chart())
        if path == "/favicon.ico":
            self.send_response(204)
            self.send_header("Content-Length", "0")
            self.end_headers()
            return None
        if path in ("/", "/index.html"):
            path = "/static/index.html"
        if path.startswith("/static/"):
            name = path[len("/static/"):]
            found = _static(name) if "/" not in name and ".." not in name else None
            if found is not None:
                ext = name[name.rfind("."):]
                return self._send(200, found[0], _TYPES.get(ext, "application/octet-stream"),
                                  found[1], cache=name == "plotly.min.js")
        return self._error(404, f"no such page: {path}")

    def do_PUT(self) -> None:  # noqa: N802
        if not self._host_ok():
            return self._error(403, "not this app's address (Host) or page (Origin)")
        if self.path.split("?", 1)[0] != "/api/design":
            return self._error(405, "PUT is for /api/design")
        self._change(lambda body: self.server.session.put_design(body))

    def do_POST(self) -> None:  # noqa: N802
        if not self._host_ok():
            return self._error(403, "not this app's address (Host) or page (Origin)")
        s = self.server.session
        action = self.path.split("?", 1)[0].removeprefix("/api/")
        if action in ("undo", "redo"):
            return self._change(lambda body: getattr(s, action)(body.get("version")))
        if action in JOB_KINDS:
            def job(body):
                start_job(s, action, time_limit=self.server.time_limit,
                          entry=_entry(s, body) if action == "fit_prefilter" else 0,
                          options=self.server.synth_options)
                return s.state()
            return self._change(job, code=202)
        if action == "cancel":
            def cancel(body):
                with s.lock:
                    if s.job is not None:
                        s.job.cancel.set()
                return s.state()
            return self._change(cancel)
        if action == "save":
            return self._change(self.server.save)
        if action == "preview":
            return self._change(s.preview)
        if action == "loop" and hasattr(s, "select_loop"):
            return self._change(lambda body: s.select_loop(body.get("loop")))
        return self._error(404, f"no such action: {self.path}")

    def _not_allowed(self) -> None:
        self.send_response(405)
        body = json.dumps({"error": f"{self.command} is not served: GET, PUT /api/design "
                                    "and POST /api/<action> are", "key": None}).encode()
        self.send_header("Allow", "GET, PUT, POST")
        self.send_header("Content-Type", "application/json")
        self.send_header("Content-Length", str(len(body)))
        self.end_headers()
        self.wfile.write(body)

    do_DELETE = do_PATCH = do_OPTIONS = do_CONNECT = do_TRACE = _not_allowed  # noqa: N815

    def do_HEAD(self) -> None:  # noqa: N802 - as the others, without a body (RFC 9110)
        self.send_response(405)
        self.send_header("Allow", "GET, PUT, POST")
        self.send_header("Content-Length", "0")
        self.end_headers()

    def _change(self, act, code: int = 200) -> None:
        try:
            body = self._body()
            if not isinstance(body, dict):
                raise SpecError("expected a JSON object")
            result = act(body)
        except SpecError as exc:
            return self._error(400, str(exc), exc.key)
        except Conflict as exc:
            return self._error(409, str(exc))
        except OSError as exc:
            return self._error(500, f"cannot write: {exc}")
        except Exception as exc:  # noqa: BLE001 - a bug: answered, the server lives on
            return self._error(500, f"internal error: {type(exc).__name__}: {exc}")
        return self._json(code, result)

"""Helpers of the ``qftsynth shape`` tests: a tiny tracking problem and a server on
127.0.0.1 started in the test and stopped at its end."""

from __future__ import annotations

import contextlib
import json
import threading
import time
import urllib.error
import urllib.request
from pathlib import Path

TINY_SPEC = """\
name = "tiny"
description = "a tiny tracking problem for the shape tests"

[plant]
num = ["k*a"]
den = ["1", "a", "0"]

[plant.parameters]
k = { nominal = 1.0, min = 1.0, max = 3.0 }
a = { nominal = 1.0, min = 1.0, max = 3.0 }

[templates]
method = "grid"
points = 3

[frequencies]
design = [0.5, 2, 20]
check = { min = 0.01, max = 200.0, points = 200 }

[verification]
points = 4
random = 20

[[specs]]
type = "stability"
bound = 1.3

[[specs]]
type = "tracking"
upper = { num = [0.6584, 19.752], den = [1, 4, 19.752] }
lower = { num = [120], den = [1, 17, 82, 120] }
band = [0.0, 5.0]

[controller]
real_zeros = 1
real_poles = 1

[prefilter]
real_poles = 2

[[hand_designs]]
name = "start"
controller = { gain = 60.0, zeros = [-2.0], poles = [-40.0] }
"""


def write_tiny(folder: Path) -> Path:
    path = folder / "tiny.toml"
    path.write_text(TINY_SPEC)
    return path


class Client:
    """JSON requests to a running server: (status, body)."""

    def __init__(self, url: str) -> None:
        self.url = url.rstrip("/")

    def __call__(self, method: str, path: str, body=None, raw: bytes | None = None,
                 headers: dict | None = None):
        data = raw if raw is not None else (None if body is None else json.dumps(body).encode())
        req = urllib.request.Request(self.url + path, method=method, data=data,
                                     headers=headers or {})
        try:
            with urllib.request.urlopen(req, timeout=30) as r:
                return r.status, json.loads(r.read())
        except urllib.error.HTTPError as exc:
            return exc.code, json.loads(exc.read())

    def wait_idle(self, timeout: float = 60.0) -> dict:
        t0 = time.time()
        while time.time() - t0 < timeout:
            code, st = self("GET", "/api/state")
            if st["busy"] is None:
                return st
            time.sleep(0.1)
        raise AssertionError(f"still busy after {timeout} s: {st['busy']}")


@contextlib.contextmanager
def running(session, **kwargs):
    """A server for ``session`` on 127.0.0.1 and a free port, stopped on exit."""
    from qftsynth.shape.server import make_server

    server = make_server(session, "127.0.0.1", 0, **kwargs)
    thread = threading.Thread(target=server.serve_forever, kwargs={"poll_interval": 0.05},
                              daemon=True)
    thread.start()
    try:
        yield server, Client(server.url)
    finally:
        server.shutdown()
        server.server_close()
        thread.join(5)

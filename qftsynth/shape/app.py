"""The ``qftsynth shape`` command: check the input, set up the session (bounds
computed once), bind the server, print its URL, open the browser, serve until
interrupted.

Takes: the command's options.  Returns: the exit status (0 on Ctrl-C; bad input
raises SpecError before anything is served, exit 2).
"""

from __future__ import annotations

import signal
import sys
import threading
from pathlib import Path

from ..errors import SpecError
from ..io.spec import load_spec
from ..model.design import Design, MultiDesign, hand_design, load_design, multiloop_hand_design
from ..model.problem import Problem
from .loops import MultiShapeSession
from .server import make_server
from .session import ShapeSession

__all__ = ["run_shape", "open_session"]


def _say(line: str) -> None:
    print(line, file=sys.stderr, flush=True)


def open_session(spec: str, *, design: str | None = None, hand: str | None = None,
                 out: str | None = None, session: str | None = None, say=_say
                 ) -> ShapeSession:
    """The session of ``spec`` (resumed from its file when it exists); SpecError on bad
    input."""
    problem = load_spec(spec)
    multi = not isinstance(problem, Problem)
    out_dir = Path(out) if out else Path("qftsynth-out") / problem.name
    if out_dir.exists() and not out_dir.is_dir():
        raise SpecError(f"--out {out_dir} exists and is not a folder")
    session_path = Path(session) if session else out_dir / "shape-session.json"
    if session_path.exists() and session_path.is_dir():
        raise SpecError(f"--session {session_path} is a folder")
    start: Design | MultiDesign | None = None
    if hand is not None:
        start = multiloop_hand_design(problem, hand) if multi else hand_design(problem, hand)
    elif design is not None:
        start = load_design(design)
        if isinstance(start, MultiDesign) != multi:
            raise SpecError("a multi-loop design ('controllers') for a single-loop problem"
                            if not multi else f"a single-loop design ('controller'); "
                            f"{problem.name} has {problem.n_loops} loops",
                            file=design, key="controllers" if not multi else "controller")
    if start is not None and session_path.exists():
        say(f"note: {session_path} exists: resuming it; the start design is its next step")
    if multi:
        s = MultiShapeSession(problem, out_dir, session_path, start=start, say=say)
    else:
        s = ShapeSession(problem, out_dir, session_path, start=start, say=say)
    if start is not None and s.history[0]["label"] != f"start: {start.name}":
        try:
            s.push_design(start, f"start: {start.name}")
        except SpecError as exc:
            raise exc.located(file=design) from None
    return s


def run_shape(spec: str, *, design: str | None = None, hand: str | None = None,
              out: str | None = None, port: int = 0, host: str = "127.0.0.1",
              no_browser: bool = False, session: str | None = None,
              time_limit: float = 120.0) -> int:
    """``qftsynth shape``; returns 0 when interrupted."""
    if not 0 <= port <= 65535:
        raise SpecError(f"--port {port}: use 0 (a free port) to 65535")
    try:
        import plotly.offline  # noqa: F401 - the page's plotting library, served from it
    except ImportError:
        raise SpecError("qftsynth shape needs the plotly package, whose plotly.js the page "
                        "uses: pip install 'qftsynth[shape]' (or pip install plotly)") from None
    if not time_limit >= 0:
        raise SpecError(f"--time-limit {time_limit:g}: use seconds >= 0")
    s = open_session(spec, design=design, hand=hand, out=out, session=session)
    try:
        server = make_server(s, host, port, time_limit=time_limit)
    except OSError as exc:
        raise SpecError(f"cannot listen on {host}:{port}: {exc.strerror or exc}") from None
    print(f"qftsynth shape: {s.problem.name} at {server.url}  (Ctrl-C to stop; session "
          f"{s.session_path})", flush=True)
    if host not in ("127.0.0.1", "localhost", "::1"):
        _say(f"note: listening on {host}: whoever reaches this address can see and change "
             "the session and write designs into " + str(s.out_dir))
    if not no_browser:
        import webbrowser

        webbrowser.open(server.url)
    previous = _stop_on_sigterm()
    try:
        server.serve_forever(poll_interval=0.2)
    except KeyboardInterrupt:
        _say("qftsynth shape: stopped; the session is saved in " + str(s.session_path))
    finally:
        server.server_close()
        if previous is not None:
            signal.signal(signal.SIGTERM, previous)
    return 0


def _stop_on_sigterm():
    """SIGTERM (a service manager, ``kill``) stops the server as Ctrl-C does; returns
    the handler it replaced (None off the main thread, where signals cannot be set)."""
    if threading.current_thread() is not threading.main_thread():
        return None

    def stop(signum, frame):
        raise KeyboardInterrupt

    return signal.signal(signal.SIGTERM, stop)

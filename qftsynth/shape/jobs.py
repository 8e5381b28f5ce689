"""Long work of a shape session, off the request path: the dense check, the
synthesizer warm-started from the current design, the tracking band G leaves
for F, and F fitted in it. One job at a time, in a thread of its own; its
progress lines and result go into the session's state; the synthesizer can be
cancelled (at its next progress line).

Takes: a :class:`~qftsynth.shape.session.ShapeSession`.  Returns: nothing; the
session's ``job``, ``last_check``, ``band`` and history change.
"""

from __future__ import annotations

import threading
import time
import traceback
from dataclasses import replace

import numpy as np

from ..analysis.mlcertificate import MultiLoopReport
from ..analysis.verify import verify
from ..errors import QFTError
from ..model.design import Design, MultiDesign, jsonable
from ..model.multiloop import MultiHandDesign
from ..synthesis.options import SynthOptions
from ..synthesis.prefilter import admissible_band, fit_prefilter_grown
from ..synthesis.run import run_synthesis
from ..threads import single_blas_thread
from .elements import elements_to_zpk, zpk_to_elements
from .export import db_list
from .mljobs import KEEP_CURVES, fit_multiloop_prefilter, multiloop_band, multiloop_summary
from .session import Conflict, ShapeSession

__all__ = ["Cancelled", "Job", "start_job", "JOB_KINDS", "report_summary"]

JOB_KINDS = ("check", "synthesize", "band", "fit_prefilter")
_KEEP_CURVES = KEEP_CURVES  # closed-loop and step curves of this many plants: the page


class Cancelled(BaseException):  # noqa: N818 - not an error: the user asked for it
    """Raised in the synthesizer's progress callback when the user cancels."""


class Job:
    """One running job: its kind, progress lines, start time and cancel flag."""

    def __init__(self, kind: str, version: int) -> None:
        self.kind = kind
        self.version = version
        self.started = time.time()
        self.lines: list[str] = []
        self.cancel = threading.Event()
        self.thread: threading.Thread | None = None

    def say(self, line: str) -> None:
        if self.cancel.is_set() and self.kind == "synthesize":
            raise Cancelled()
        self.lines.append(line)
        del self.lines[:-40]

    def describe(self) -> dict:
        return {"task": self.kind, "elapsed_s": round(time.time() - self.started, 1),
                "progress": self.lines[-8:], "cancellable": self.kind == "synthesize",
                "cancelling": self.cancel.is_set(), "design_version": self.version}


def start_job(session: ShapeSession, kind: str, *, time_limit: float = 120.0,
              seed: int = 0, entry: int = 0, options: SynthOptions | None = None) -> Job:
    """Start ``kind`` on the current design; Conflict when a job already runs.
    ``entry``: the prefilter a multi-loop ``fit_prefilter`` fits (an index into the
    tracked references); ``options``: the synthesizer's (default SynthOptions();
    its seed, time limit, start and n_jobs = 1 are set here)."""
    if kind not in JOB_KINDS:
        raise ValueError(f"unknown job {kind!r}")
    with session.lock:
        if session.job is not None:
            raise Conflict(f"busy: {session.job.kind} is running (cancel it or wait)")
        if kind in ("band", "fit_prefilter") and not session.problem.has_tracking:
            raise Conflict("the problem has no tracking spec: there is no prefilter")
        job = Job(kind, session.version)
        design = session.design()
        session.job = job
    run = {"check": _check, "synthesize": _synthesize, "band": _band,
           "fit_prefilter": _fit_prefilter}[kind]

    def target() -> None:
        try:
            with single_blas_thread():
                run(session, job, design, time_limit=time_limit, seed=seed, entry=entry,
                    options=options)
        except Cancelled:
            job.lines.append("cancelled")
            _finish(session, job, error="cancelled")
            return
        except (QFTError, ValueError, np.linalg.LinAlgError) as exc:
            _finish(session, job, error=f"{kind} failed: {exc}")
            return
        except Exception as exc:  # noqa: BLE001 - a bug: shown on the page, server lives
            detail = "".join(traceback.format_exception_only(type(exc), exc)).strip()
            _finish(session, job, error=f"internal error in {kind}: {detail}")
            return
        _finish(session, job)

    job.thread = threading.Thread(target=target, name=f"qftsynth-shape-{kind}", daemon=True)
    job.thread.start()
    return job


def _finish(session: ShapeSession, job: Job, error: str | None = None) -> None:
    with session.lock:
        if session.job is job:
            session.job = None
        session.last_job = {"task": job.kind, "error": error,
                            "seconds": round(time.time() - job.started, 2),
                            "progress": job.lines[-8:]}


def report_summary(report, version: int) -> dict:
    """A check's Report for the page: the design.json checks, the table, family
    stability, and a few plants' closed-loop magnitudes and step responses (a
    multi-loop report: the checks, the table and the stability)."""
    if isinstance(report, MultiLoopReport):
        return multiloop_summary(report, version)
    closed = {}
    for name, env in report.envelopes.items():
        entry = {"max_db": db_list(env["max"]), "min_db": db_list(env["min"])}
        if env.get("bound") is not None:
            entry["bound_db"] = db_list(env["bound"])
        if env.get("lower") is not None:
            entry["lower_db"] = db_list(env["lower"])
        curves = report.curves.get(name)
        if curves is not None and len(curves):
            entry["curves_db"] = [db_list(c) for c in curves[:_KEEP_CURVES]]
        closed[name] = entry
    steps = None
    if report.step is not None and report.step.curves_y is not None:
        st = report.step
        steps = {"t": np.asarray(st.t).tolist(),
                 "y": [np.asarray(c).tolist() for c in st.curves_y[:_KEEP_CURVES]]}
    return jsonable({
        "version": version, "certified": bool(report.certified),
        "checks": [c.to_dict() for c in report.checks + report.step_checks],
        "table": report.table() + ("\n" + report.box.table() if report.box is not None
                                   else ""),
        "family_stability": report.stability_dict(), "notes": list(report.notes),
        "omega": report.omega, "closed_loop": closed, "steps": steps})


def _check(session: ShapeSession, job: Job, design: Design, **_) -> None:
    job.say(f"verifying on the dense grid and over the parameter box (design version "
            f"{job.version}) …")
    report = verify(session.problem, design)
    summary = report_summary(report, job.version)
    job.say("CERTIFIED" if report.certified else "NOT CERTIFIED")
    with session.lock:
        session.last_check = summary
        session.last_report = report if session.version == job.version else None


def _synthesize(session: ShapeSession, job: Job, design: Design, *, time_limit: float,
                seed: int, options: SynthOptions | None = None, **_) -> None:
    t0 = time.perf_counter()
    problem = session.problem
    if isinstance(design, MultiDesign):  # loop by loop, the current design a start
        opts = replace(options or SynthOptions(), seed=seed, n_jobs=1,
                       time_limit=time_limit or None, start=None)
        start = MultiHandDesign("start:shape", design.controllers, design.prefilters)
        problem = replace(problem, hand_designs=(start, *problem.hand_designs))
    else:
        opts = replace(options or SynthOptions(), seed=seed, n_jobs=1,
                       time_limit=time_limit or None, start=design)

    def progress(line: str) -> None:
        job.say(f"[{time.perf_counter() - t0:6.1f} s] {line}")

    result = run_synthesis(problem, options=opts, progress=progress)
    khf = _khf_sum(result.design)
    job.say(f"synthesized: khf {khf:.2f} dB, "
            + ("CERTIFIED" if result.report.certified else "NOT CERTIFIED"))
    kept = _keeps_current(session, job, design, result.report.certified, khf)
    if kept:
        job.say(kept)
        return
    with session.lock:
        session.push_design(result.design, "synthesize from here "
                            f"({khf:.2f} dB"
                            + (", certified)" if result.report.certified else ")"))
        session.last_check = report_summary(result.report, session.version)
        session.last_report = result.report


def _khf_sum(design) -> float:
    khf = design.khf_db
    return float(sum(khf) if isinstance(khf, tuple) else khf)


def _keeps_current(session: ShapeSession, job: Job, design, certified: bool,
                   khf: float) -> str:
    """Why the synthesizer's result does not replace the design it started from ("" when
    it does): a certified current design (by the last check of this version, else by
    a check now, done only when the result is not certified) gives way only to a
    certified result of no higher khf."""
    with session.lock:
        last = session.last_check
    current = bool(last["certified"]) if last and last.get("version") == job.version \
        else None
    if not certified and current is None:
        job.say("the result is not certified: checking the design it started from …")
        current = bool(verify(session.problem, design).certified)
    if not current:
        return ""
    if not certified:
        return ("the result is not certified and the design it started from is: the "
                "current design is kept")
    own = _khf_sum(design)
    if khf > own + 1e-9:
        return (f"the result ({khf:.2f} dB) is above the certified design it started from "
                f"({own:.2f} dB): the current design is kept")
    return ""


def _band(session: ShapeSession, job: Job, design: Design, **_) -> None:
    job.say("the family's closed loops with G (no prefilter) …")
    if isinstance(design, MultiDesign):
        band = multiloop_band(session.problem, design)[0]
    else:
        band, _ = tracking_band(session, design)
    band["version"] = job.version
    with session.lock:
        session.band = band


def tracking_band(session: ShapeSession, design: Design) -> tuple[dict, tuple]:
    """The band G leaves for |F| (dB) over the tracking band: [lower/min|T|,
    upper/max|T|] over the verified family (JSON), and (omega, max|T|, min|T|) of
    the check it came from."""
    g_only = Design(design.controller_zpk, None, problem=design.problem,
                    sampling_period=design.sampling_period)
    report = verify(session.problem, g_only, time_domain=False, box_search=False)
    if report.spread is None:
        raise ValueError("no tracking spread in the check (no tracking spec?)")
    sp = report.spread
    w, lo, hi = admissible_band(session.problem, report.omega, sp.t_max, sp.t_min)
    return jsonable({"omega": w, "lo_db": lo, "hi_db": hi}), (report.omega, sp.t_max,
                                                               sp.t_min)


def _fit_prefilter(session: ShapeSession, job: Job, design: Design, *, seed: int,
                   entry: int = 0, **_) -> None:
    if isinstance(design, MultiDesign):
        return _fit_multiloop(session, job, design, seed, entry)
    job.say("the band G leaves …")
    band, (omega, t_max, t_min) = tracking_band(session, design)
    job.say("fitting F inside it …")
    fit = fit_prefilter_grown(session.problem, omega, t_max, t_min,
                              session.problem.prefilter, seed=seed)
    job.say(f"F fitted: clearance {fit.clearance_db:+.3f} dB ({fit.status})")
    f = fit.zpk
    if session.period is not None:
        # F(s) fitted on the continuous band; in z by the matched map of its elements
        f = elements_to_zpk(zpk_to_elements(f, None), session.period)
    with session.lock:
        cur = session.design()
        session.push_design(Design(cur.controller_zpk, f, problem=cur.problem,
                                   sampling_period=session.period),
                            f"fit prefilter ({fit.clearance_db:+.2f} dB)")
        band["version"] = session.version
        session.band = band


def _fit_multiloop(session: ShapeSession, job: Job, design: MultiDesign, seed: int,
                   entry: int) -> None:
    job.say("the band the loops leave (the multi-loop closed loop, F = I) …")
    band, omega, spread = multiloop_band(session.problem, design)
    label = band["entries"][entry]["label"]
    job.say(f"fitting {label} inside it …")
    fitted, fit = fit_multiloop_prefilter(session.problem, design, entry, omega,
                                          spread[entry], seed=seed,
                                          diagonal=getattr(session, "diagonal", None))
    job.say(f"{label} fitted: clearance {fit.clearance_db:+.3f} dB ({fit.status})")
    with session.lock:
        cur = session.design()
        fs = list(cur.prefilters) if cur.prefilters is not None else \
            list(fitted.prefilters)
        fs[entry] = fitted.prefilters[entry]
        session.push_design(replace(cur, prefilters=tuple(fs)),
                            f"fit {label.split()[0]} ({fit.clearance_db:+.2f} dB)")
        band["version"] = session.version
        session.band = band

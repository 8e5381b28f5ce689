"""Command line: ``qftsynth synth | check | bounds | shape`` (CONTRACT §3, §9).

Exit status: 0 success (all specs hold), 1 a check fails, 2 bad input (one
message naming the file, table and key; no traceback; nothing written).
Every option's help states its default; each command's help ends with its
exit statuses and where the documentation is (docs/cli.md, docs/spec.md).
"""

from __future__ import annotations

import argparse
import sys
import textwrap
import time
from pathlib import Path

from .errors import QFTError, SpecError

__all__ = ["main"]

_DOCS = "docs: docs/cli.md, docs/spec.md"
_EXIT = {
    "synth": ("0  a certified design was found (design.json, report.md, figures)",
              "1  none certified: the best-effort design is written, \"certified\": false, "
              "with a diagnosis",
              "2  bad input (one message naming the file, table and key; nothing written)"),
    "check": ("0  every spec holds and every closed loop is stable",
              "1  any spec fails or any closed loop is unstable",
              "2  bad input (one message naming the file, table and key; nothing written)"),
    "bounds": ("0  the templates and bounds were written",
               "2  bad input (one message naming the file, table and key; nothing written)"),
    "shape": ("0  stopped with Ctrl-C (the session is saved)",
              "2  bad input, before anything is served (one message naming the file, "
              "table and key)"),
}


def _epilog(*commands: str) -> str:
    """Exit statuses of ``commands`` and the docs' pointer, for a help's epilog."""
    lines = ["exit status:"]
    for command in commands:
        if len(commands) > 1:
            lines.append(f"  {command}:")
        pad = "    " if len(commands) > 1 else "  "
        lines += [pad + row for row in _EXIT[command]]
    if len(commands) > 1:
        lines.append("  any command: 3 an internal error (a bug), 130 interrupted")
    lines += ["", _DOCS]
    return "\n".join(lines)


def _version() -> str:
    from importlib.metadata import PackageNotFoundError, version

    try:
        return version("qftsynth")
    except PackageNotFoundError:  # run from a source tree that was never installed
        return "unknown (not installed)"


class _Parser(argparse.ArgumentParser):
    def error(self, message: str) -> None:  # one clear line, exit 2
        self.print_usage(sys.stderr)
        print(f"qftsynth: error: {message}", file=sys.stderr)
        raise SystemExit(2)


class _Help(argparse.RawDescriptionHelpFormatter):
    """Descriptions and epilogs as written (an epilog's lines are a table; a
    description is wrapped by :func:`_wrap`)."""


def _wrap(text: str) -> str:
    return textwrap.fill(text, 78)


def _parser() -> argparse.ArgumentParser:
    from .synthesis.lowerbound import LOWER_BOUND_SECONDS

    p = _Parser(prog="qftsynth", description="Robust controller design by Quantitative "
                "Feedback Theory (QFT).", epilog=_epilog("synth", "check", "bounds", "shape"),
                formatter_class=_Help)
    p.add_argument("--version", action="version", version=f"qftsynth {_version()}",
                   help="print the installed version and exit")
    sub = p.add_subparsers(dest="command", required=True, parser_class=_Parser)
    s = sub.add_parser("synth", help="synthesize G (and F), verify, write design.json and a "
                       "report", description=_wrap("Synthesize G (and F), verify the result on "
                       "the dense grid and over the parameter box, write design.json, "
                       "design.m (G and F for MATLAB), report.md and figures."),
                       epilog=_epilog("synth"), formatter_class=_Help)
    s.add_argument("spec", help="spec file (TOML)")
    s.add_argument("--out", metavar="DIR",
                   help="output folder (default: ./qftsynth-out/<name>/, <name> the spec's "
                        "name)")
    s.add_argument("--seed", type=int, default=0, metavar="N",
                   help="random seed of the global stage and the multistart (default: "
                        "%(default)s)")
    s.add_argument("--jobs", type=int, default=2, metavar="N",
                   help="parallel workers (joblib), -1 = every core (default: %(default)s)")
    s.add_argument("--starts", type=int, default=None, metavar="N",
                   help="random NLP starts per controller sign besides the global stage's "
                        "seeds (default: 2)")
    s.add_argument("--time-limit", type=float, default=300.0, metavar="S",
                   help="wall-time limit in seconds, 0 = none: synth then stops with its "
                        "best design and says which stage was cut short (default: 300)")
    s.add_argument("--lower-bound", type=float, default=LOWER_BOUND_SECONDS, metavar="S",
                   help="seconds for a proven lower bound on khf over the structure and root "
                        "box after the synthesis (design.json khf_lower_bound_db, report.md), "
                        "0 = skip (default: %(default)g)")
    s.add_argument("--start", metavar="FILE",
                   help="a design.json to start from (an earlier design of this problem, "
                        "of the same kind: continuous or at the spec's sampling period) "
                        "(default: none, the search starts afresh)")
    c = sub.add_parser("check", help="verify a given design on the dense grid",
                       description=_wrap("Verify a given design on the dense grid and over the "
                       "parameter box; print a table of every spec, its worst excess (dB) "
                       "and where, and how many closed loops are unstable."),
                       epilog=_epilog("check"), formatter_class=_Help)
    c.add_argument("spec", help="spec file (TOML)")
    g = c.add_mutually_exclusive_group(required=True)
    g.add_argument("--design", metavar="FILE",
                   help="design.json to check (default: none; give --design or --hand)")
    g.add_argument("--hand", metavar="NAME",
                   help="name of a [[hand_designs]] entry of the spec (default: none; give "
                        "--design or --hand)")
    c.add_argument("--out", metavar="DIR",
                   help="write report.md, check.json, design.m and figures to this folder "
                        "(default: none, print only)")
    c.add_argument("--jobs", type=int, default=1, metavar="N",
                   help="parallel workers for callable plants (default: %(default)s)")
    b = sub.add_parser("bounds", help="compute templates and bounds, write JSON/NPZ and plots",
                       description=_wrap("Compute templates and QFT bounds, write them (JSON, NPZ) "
                       "and Nichols charts."), epilog=_epilog("bounds"), formatter_class=_Help)
    b.add_argument("spec", help="spec file (TOML)")
    b.add_argument("--out", metavar="DIR",
                   help="output folder (default: ./qftsynth-out/<name>/, <name> the spec's "
                        "name)")
    b.add_argument("--phase-step", type=float, default=1.0, metavar="DEG",
                   help="phase grid step in degrees; must divide 360 and lie in [0.05, 10] "
                        "(default: %(default)g)")
    b.add_argument("--jobs", type=int, default=1, metavar="N",
                   help="parallel workers (default: %(default)s)")
    _shape_parser(sub)
    return p


def _shape_parser(sub) -> None:
    h = sub.add_parser("shape", help="interactive loop shaping in the browser (a local web "
                       "app)", description=_wrap("Start a local web app for SPEC: the Nichols "
                       "chart with the bounds and the nominal loop, the controller's elements "
                       "to add, edit, drag and delete, live margins, the check, the "
                       "synthesizer from the current design, the prefilter against the "
                       "tracking band, save. Prints its URL; runs until Ctrl-C. "
                       "docs/shape.md"), epilog=_epilog("shape"), formatter_class=_Help)
    h.add_argument("spec", help="spec file (TOML)")
    g = h.add_mutually_exclusive_group()
    g.add_argument("--design", metavar="FILE",
                   help="design.json to start from (default: the session's last design, "
                        "or G = 1)")
    g.add_argument("--hand", metavar="NAME",
                   help="a [[hand_designs]] entry of the spec to start from (default: none)")
    h.add_argument("--out", metavar="DIR",
                   help="output folder for saved designs and the session (default: "
                        "./qftsynth-out/<name>/)")
    h.add_argument("--port", type=int, default=0, metavar="N",
                   help="TCP port (default: 0, a free port)")
    h.add_argument("--host", default="127.0.0.1", metavar="H",
                   help="address to listen on (default: %(default)s, this machine only)")
    h.add_argument("--no-browser", action="store_true",
                   help="do not open a browser (default: open one)")
    h.add_argument("--session", metavar="FILE",
                   help="autosave file, resumed when it exists (default: "
                        "DIR/shape-session.json)")
    h.add_argument("--time-limit", type=float, default=120.0, metavar="S",
                   help="wall-time limit of 'synthesize from here' in seconds, 0 = none "
                        "(default: %(default)g)")


def _progress(msg: str) -> None:
    print(msg, file=sys.stderr, flush=True)


def main(argv: list[str] | None = None) -> int:
    try:
        args = _parser().parse_args(argv)
    except SystemExit as exc:  # --help and --version (0), a usage error (2)
        return exc.code if isinstance(exc.code, int) else 2
    try:
        from .threads import single_blas_thread

        with single_blas_thread():  # (the figures and reports too)
            if args.command == "synth":
                return _synth(args)
            if args.command == "check":
                return _check(args)
            if args.command == "bounds":
                return _bounds(args)
            if args.command == "shape":
                return _shape(args)
    except SpecError as exc:
        print(f"qftsynth: error: {exc}", file=sys.stderr)
        return 2
    except QFTError as exc:
        print(f"qftsynth: error: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("qftsynth: interrupted", file=sys.stderr)
        return 130
    except Exception as exc:  # noqa: BLE001 - a bug: say so in one line, keep the detail
        import traceback

        detail = "".join(traceback.format_exception_only(type(exc), exc)).strip()
        print(f"qftsynth: internal error: {detail} (please report this with the spec file; "
              "set QFTSYNTH_DEBUG=1 for the traceback)", file=sys.stderr)
        import os

        if os.environ.get("QFTSYNTH_DEBUG"):
            traceback.print_exc()
        return 3
    return 2


def _check(args: argparse.Namespace) -> int:
    from .analysis.verify import verify
    from .io.export import write_matlab
    from .io.report import write_check_report
    from .io.spec import load_spec
    from .model.design import Design, hand_design, load_design
    from .model.problem import Problem
    from .qft.bounds import bounds as compute_bounds
    from .qft.templates import templates as compute_templates

    problem = load_spec(args.spec)
    if not isinstance(problem, Problem):  # CONTRACT §8
        return _check_multiloop(args, problem)
    if args.hand is not None:
        design = hand_design(problem, args.hand)
    else:
        design = load_design(args.design)
        if not isinstance(design, Design):
            raise SpecError(f"a multi-loop design ('controllers'), and {problem.name} is a "
                            "single-loop problem", file=args.design, key="controllers")
        if design.problem and design.problem != problem.name:
            _progress(f"note: design was made for problem '{design.problem}', checking it "
                      f"against '{problem.name}'")
    t0 = time.perf_counter()
    _progress(f"verifying '{design.name}' on {problem.name} …")
    report = verify(problem, design, n_jobs=args.jobs)
    _progress(f"  {report.sampling}; {report.omega.size} frequencies "
              f"({time.perf_counter() - t0:.1f} s)")
    print(f"{problem.name} / {design.name}: khf = {design.high_frequency_gain:.6g} "
          f"({design.khf_db:.2f} dB)")
    print(report.table())
    if report.box is not None:
        print(report.box.table())
    if report.step is not None:
        st = report.step
        import numpy as np

        print(_step_line(st))
        if st.overshoot_samples_pct is not None:
            print(f"  (sampled loop, continuous output: at the sampling instants alone the "
                  f"overshoot is up to {np.nanmax(st.overshoot_samples_pct):.2f} %)")
    for n in report.notes:
        print(f"note: {n}")
    print("CERTIFIED" if report.certified else "NOT CERTIFIED")
    if args.out:
        out = Path(args.out)
        _progress("computing templates and bounds for the figures …")
        tpl = compute_templates(problem, n_jobs=args.jobs)
        bnd = compute_bounds(problem, tpl, n_jobs=1)
        paths = write_check_report(out, problem, design, report, bnd, tpl)
        paths = [*paths, write_matlab(design, out / "design.m", problem_name=problem.name,
                                      report=report)]
        _progress(f"wrote {len(paths)} files to {out}/")
    return 0 if report.certified else 1


def _check_multiloop(args: argparse.Namespace, problem) -> int:
    """``check`` of a multi-loop problem (CONTRACT §8): the design on the multi-loop
    closed loop itself, one row per spec entry."""
    from .analysis.multiloop import verify_multiloop
    from .io.mlreport import write_multiloop_check
    from .model.design import MultiDesign, load_design, multiloop_hand_design
    from .model.precompensator import precompensated

    if args.hand is not None:
        design = multiloop_hand_design(problem, args.hand)
    else:
        design = load_design(args.design)
        if not isinstance(design, MultiDesign):
            raise SpecError(f"a single-loop design ('controller'); {problem.name} has "
                            f"{problem.n_loops} loops and needs 'controllers'",
                            file=args.design, key="controller")
        if design.problem and design.problem != problem.name:
            _progress(f"note: design was made for problem '{design.problem}', checking it "
                      f"against '{problem.name}'")
    problem, design = precompensated(problem, design)  # G = Gα·diag(g): on P·Gα
    t0 = time.perf_counter()
    _progress(f"verifying '{design.name}' on {problem.name} ({problem.n_loops} loops) …")
    report = verify_multiloop(problem, design)
    _progress(f"  {report.sampling}; {report.omega.size} frequencies "
              f"({time.perf_counter() - t0:.1f} s)")
    khf = ", ".join(f"{label} {k:.2f} dB" for label, k in zip(problem.loop_labels,
                                                              report.khf_db, strict=True))
    print(f"{problem.name} / {design.name}: khf {khf} (sum {sum(report.khf_db):.2f} dB)")
    print(report.table())
    if report.box is not None:
        print(report.box.table())
    for n in report.notes:
        print(f"note: {n}")
    print("CERTIFIED" if report.certified else "NOT CERTIFIED")
    if args.out:
        paths = write_multiloop_check(Path(args.out), problem, design, report,
                                      n_jobs=args.jobs)
        _progress(f"wrote {len(paths)} files to {args.out}/")
    return 0 if report.certified else 1


def _single_loop(problem, command: str) -> None:
    """``bounds`` is for single-loop problems yet."""
    from .model.problem import Problem

    if not isinstance(problem, Problem):
        raise SpecError(f"{command} of a multi-loop problem is not available yet; check its "
                        f"hand designs with: qftsynth check {problem.source} --hand NAME",
                        file=problem.source)


def _start_design(problem, path: str):
    """``synth --start FILE``: the design.json to start from, of the spec's kind (a
    continuous design for a continuous problem, a design in z at the spec's period
    for a sampled one); bad input (exit 2) naming the file otherwise."""
    from .model.design import load_design

    design = load_design(path)  # an unreadable or malformed file names itself
    period = problem.digital.period if problem.digital is not None else None
    have = design.sampling_period
    if (have is None) != (period is None):
        made = "a continuous design" if have is None else f"a digital design (T = {have:g} s)"
        needs = (f"a digital design at the spec's period T = {period:g} s" if period is not None
                 else "a continuous design (the spec has no [sampling] table)")
        raise SpecError(f"--start: {made}, but {problem.name} needs {needs}", file=path,
                        key="sampling_period")
    if period is not None and abs(have - period) > 1e-12 * period:
        raise SpecError(f"--start: the design was made at sampling_period = {have:g} s, the "
                        f"spec samples at T = {period:g} s", file=path, key="sampling_period")
    if design.problem and design.problem != problem.name:
        _progress(f"note: the start design was made for problem '{design.problem}', starting "
                  f"{problem.name} from it")
    return design


def _step_line(st) -> str:
    """The family's step-response summary; where a figure is infinite (a response that
    has not settled, an effort not computed) it says so with the simulated window
    0 … t_end instead of printing "inf"."""
    import numpy as np

    window = f"the 0 … {float(st.t[-1]):.4g} s window" if st.t.size else "the window"
    n = int(st.settling_time.size)
    settle = np.asarray(st.settling_time, float)
    label = f"{100 * st.settling_band:g} % settling"
    if n == 0:
        settling = f"{label}: no stable closed loop to simulate"
    elif np.all(np.isfinite(settle)):
        settling = f"{label} up to {np.max(settle):.4g} s"
    else:
        late = int(np.sum(~np.isfinite(settle)))
        settling = (f"{label}: {late} of {n} responses not settled within {window}"
                    + (f" (the others by {np.max(settle[np.isfinite(settle)]):.4g} s)"
                       if late < n else ""))
    peak = np.asarray(st.peak_u, float)
    if peak.size and np.all(np.isfinite(peak)):
        effort = f"peak |u| up to {np.max(peak):.4g}" + ("" if st.u_bounded else
                                                          f" within {window}")
    elif peak.size and not st.u_bounded:
        effort = "peak |u| unbounded (an improper controller: more zeros than poles)"
    elif peak.size:
        effort = f"peak |u| not finite within {window}"
    else:
        effort = "peak |u|: none simulated"
    over = np.asarray(st.overshoot_pct, float)
    overshoot = (f"overshoot up to {np.nanmax(over):.2f} %" if np.any(np.isfinite(over))
                 else "overshoot: none simulated")
    return f"step responses: {overshoot}, {settling}, {effort}"


def _synth(args: argparse.Namespace) -> int:
    from .io.export import write_matlab
    from .io.report import write_synthesis_report
    from .io.spec import load_spec
    from .model.problem import Problem
    from .synthesis.options import SynthOptions
    from .synthesis.run import run_synthesis

    if args.jobs == 0 or args.jobs < -1:
        raise SpecError(f"--jobs {args.jobs}: use a positive count or -1 (all cores)")
    if args.starts is not None and args.starts < 0:
        raise SpecError("--starts must be at least 0")
    if not args.time_limit >= 0 or args.time_limit == float("inf"):
        raise SpecError(f"--time-limit {args.time_limit:g}: use a number of seconds >= 0 "
                        "(0 = no limit)")
    if not args.lower_bound >= 0 or args.lower_bound == float("inf"):
        raise SpecError(f"--lower-bound {args.lower_bound:g}: use a number of seconds >= 0 "
                        "(0 = skip)")
    problem = load_spec(args.spec)
    out = Path(args.out) if args.out else Path("qftsynth-out") / problem.name
    if out.exists() and not out.is_dir():
        raise SpecError(f"--out {out} exists and is not a folder")
    if not isinstance(problem, Problem):  # CONTRACT §8
        return _synth_multiloop(args, problem, out)
    start = None if args.start is None else _start_design(problem, args.start)
    opts = SynthOptions(seed=args.seed, n_jobs=args.jobs,
                        time_limit=args.time_limit or None, lower_bound=args.lower_bound,
                        **({"n_starts": args.starts} if args.starts is not None else {}),
                        **({"start": start} if start is not None else {}))
    t0 = time.perf_counter()
    _progress(f"synthesizing {problem.name}: controller {problem.controller.describe()}"
              + (f", prefilter {problem.prefilter.describe()}"
                 + ("" if problem.prefilter.given else " (default; grown if it cannot fit)")
                 if problem.prefilter else ""))
    result = run_synthesis(problem, options=opts,
                           progress=lambda s: _progress(f"[{time.perf_counter() - t0:6.1f} s] "
                                                        f"{s}"))
    design = result.design
    report = result.report
    var = "z" if design.sampling_period is not None else "s"
    if design.extra.get("controller_found", True):
        print(f"{problem.name}: G({var}) = {design.controller_zpk.describe(var)}")
    elif "closest" in design.extra:
        print(f"{problem.name}: no controller of the structure meets the specs; the closest "
              f"found (design.json): G({var}) = {design.controller_zpk.describe(var)}")
    else:
        print(f"{problem.name}: no controller found (design.json holds G = 1, the plant "
              "alone, verified as such)")
    if design.prefilter_zpk is not None:
        print(f"{problem.name}: F({var}) = {design.prefilter_zpk.describe(var)}")
    print(f"khf = {design.high_frequency_gain:.6g} ({design.khf_db:.2f} dB)")
    bound = design.extra.get("khf_lower_bound") or {}
    if bound.get("statement"):
        print(f"lower bound: {bound['statement']}")
    print(report.table())
    for line in result.diagnosis:
        print(f"diagnosis: {line}")
    if result.design.extra.get("cut_short"):
        print(f"time limit ({args.time_limit:g} s) reached; cut short: "
              + ", ".join(result.design.extra["cut_short"]))
    print("CERTIFIED" if report.certified else "NOT CERTIFIED")
    _progress(f"writing design.json, design.m, report.md and the figures to {out}/ …")
    paths = write_synthesis_report(out, problem, result)
    paths = [*paths, write_matlab(design, out / "design.m", problem_name=problem.name,
                                  report=report)]
    _progress(f"wrote {len(paths)} files to {out}/ ({time.perf_counter() - t0:.1f} s)")
    return 0 if report.certified else 1


def _synth_multiloop(args: argparse.Namespace, problem, out: Path) -> int:
    """``synth`` of a multi-loop problem (CONTRACT §8): loop by loop, certified on the
    multi-loop closed loop; design.json with ``controllers``, report.md, figures."""
    from .io.mlsynth import write_multiloop_synthesis
    from .model.precompensator import precompensated
    from .synthesis.options import SynthOptions
    from .synthesis.run import run_synthesis

    if args.start is not None:
        raise SpecError("--start is for single-loop problems; a multi-loop synthesis "
                        "starts from the spec's hand designs (each loop's controller is a "
                        "start of that loop)", key="start")
    opts = SynthOptions(seed=args.seed, n_jobs=args.jobs, time_limit=args.time_limit or None,
                        **({"n_starts": args.starts} if args.starts is not None else {}))
    t0 = time.perf_counter()
    structures = "; ".join(f"{label}: {c.describe()}" for label, c in
                           zip(problem.loop_labels, problem.controllers, strict=True))
    _progress(f"synthesizing {problem.name}, {problem.n_loops} loops"
              + (" (cascade)" if problem.cascade is not None else "") + f": {structures}")
    result = run_synthesis(problem, options=opts,
                           progress=lambda s: _progress(f"[{time.perf_counter() - t0:6.1f} s] "
                                                        f"{s}"))
    design, report = result.design, result.report
    for label, g, khf in zip(problem.loop_labels, design.controllers, design.khf_db,
                             strict=True):
        print(f"{problem.name}: {label}: g(s) = {g.describe()}  (khf {khf:.2f} dB)")
    if design.prefilters is not None:
        for loop, f in zip(problem.tracking_loops, design.prefilters, strict=True):
            print(f"{problem.name}: prefilter of reference {loop + 1}: f(s) = {f.describe()}")
    print(f"loop order: {', '.join(problem.loop_labels[i] for i in result.loop_order)} "
          f"({result.order_reason})")
    print(f"khf per loop: {', '.join(f'{x:.2f}' for x in design.khf_db)} dB; sum "
          f"{sum(design.khf_db):.2f} dB")
    print(report.table())
    if report.box is not None:
        print(report.box.table())
    for line in result.notes:
        print(f"note: {line}")
    for line in result.diagnosis:
        print(f"diagnosis: {line}")
    print("CERTIFIED" if report.certified else "NOT CERTIFIED")
    _progress(f"writing design.json, report.md and the figures to {out}/ …")
    paths = write_multiloop_synthesis(out, precompensated(problem)[0], result,
                                      n_jobs=args.jobs)
    _progress(f"wrote {len(paths)} files to {out}/ ({time.perf_counter() - t0:.1f} s)")
    return 0 if report.certified else 1


def _shape(args: argparse.Namespace) -> int:
    from .shape.app import run_shape

    return run_shape(args.spec, design=args.design, hand=args.hand, out=args.out,
                     port=args.port, host=args.host, no_browser=args.no_browser,
                     session=args.session, time_limit=args.time_limit)


def _bounds(args: argparse.Namespace) -> int:
    from .io.report import write_bounds
    from .io.spec import load_spec
    from .qft.bounds import bounds as compute_bounds
    from .qft.templates import templates as compute_templates

    if not (0.05 <= args.phase_step <= 10.0) or 360.0 / args.phase_step % 1 > 1e-9:
        raise SpecError(f"--phase-step {args.phase_step:g} must divide 360 and lie in "
                        "[0.05, 10] degrees")
    problem = load_spec(args.spec)
    _single_loop(problem, "bounds")
    out = Path(args.out) if args.out else Path("qftsynth-out") / problem.name
    t0 = time.perf_counter()
    tpl = compute_templates(problem, n_jobs=args.jobs)
    _progress(f"templates: {tpl.n_plants} plants × {tpl.omega.size} frequencies "
              f"({tpl.sampling}) {time.perf_counter() - t0:.1f} s")
    t1 = time.perf_counter()
    bnd = compute_bounds(problem, tpl, n_phase=int(round(360.0 / args.phase_step)),
                         n_jobs=args.jobs)
    _progress(f"bounds: {len(problem.specs)} specs, {bnd.phase_deg.size} phases "
              f"{time.perf_counter() - t1:.1f} s")
    for inf in bnd.infeasible:
        print(f"infeasible: {inf.spec} at ω = {inf.omega:g} rad/s: {inf.reason}")
    paths = write_bounds(out, problem, bnd, tpl)
    print(f"wrote {len(paths)} files to {out}/")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

"""The report of a multi-loop check on disk: report.md, check.json and the figures
(per loop its QFT bounds with every other loop fixed at the design and its nominal
loop on a Nichols chart, and its loops over the plants; per closed-loop matrix its
entries against their bounds; the step responses of every output to every
reference and disturbance).

Takes: MultiLoopProblem, MultiDesign, MultiLoopReport.  Writes: files in an output
folder; returns the paths written.
"""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np

from ..analysis.certificate import fmt_db
from ..analysis.mlcertificate import MultiLoopReport
from ..model.design import MultiDesign, jsonable
from ..model.multiloop import MultiLoopProblem
from ..synthesis.mlbounds import loop_bounds
from . import mlplots

__all__ = ["write_multiloop_check", "multiloop_markdown", "save_multiloop_figures"]

_GROUPS = {"r": "the references (through F)", "d_out": "output disturbances",
           "d_in": "input disturbances (at the plant inputs)"}


def write_multiloop_check(out: Path, problem: MultiLoopProblem, design: MultiDesign,
                          report: MultiLoopReport, n_jobs: int = 1) -> list[Path]:
    """report.md, check.json (the design.json form of CONTRACT §8 with the certificate)
    and the figures (on ``n_jobs`` processes: :func:`save_multiloop_figures`), in
    ``out``."""
    out.mkdir(parents=True, exist_ok=True)
    figures = save_multiloop_figures(out, problem, report, design, n_jobs=n_jobs)
    (out / "report.md").write_text(multiloop_markdown(problem, design, report, figures))
    (out / "check.json").write_text(json.dumps(jsonable(design.to_dict(report)), indent=2)
                                    + "\n")
    return [out / "report.md", out / "check.json", *figures]


def save_multiloop_figures(out: Path, problem: MultiLoopProblem, report: MultiLoopReport,
                           design: MultiDesign | None = None, n_jobs: int = 1) -> list[Path]:
    """The figures of a multi-loop check in ``out``: with ``design``, per loop its QFT
    bounds at the design frequencies with every other loop fixed at the design and
    its nominal loop (``nichols_<loop>.png``); per loop its loops over the plants
    against its own |S|, |T| contours (``nichols_<loop>_plants.png``); per
    closed-loop matrix its entries against their bounds; the step responses to the
    references, the output and the input disturbances.

    With ``n_jobs`` other than 1 the figures are split by their expected cost
    between this process and ``n_jobs`` - 1 joblib worker processes (-1: one per
    core; after a synthesis, the NLP starts' workers, the package imported): drawing
    is Python work that threads would not share, and each worker gets the report
    once. The files are the same either way."""
    jobs = _figure_jobs(problem, report, design)
    workers = _workers(n_jobs, len(jobs))
    if workers == 1:
        return _draw(out, problem, report, design, jobs)
    from concurrent.futures import ThreadPoolExecutor

    from joblib import Parallel, delayed

    batches = _balanced(jobs, workers)
    # (joblib runs n_jobs=1 in this process: at least 2, the NLP starts' executor)
    parallel = Parallel(n_jobs=max(2, workers - 1))
    with ThreadPoolExecutor(max_workers=1) as waiter:
        rest = waiter.submit(parallel, (delayed(_draw)(out, problem, report, design, b)
                                        for b in batches[1:]))
        drawn = [_draw(out, problem, report, design, batches[0]), *rest.result()]
    where = {job: path for batch, paths in zip(batches, drawn, strict=True)
             for job, path in zip(batch, paths, strict=True)}
    return [where[job] for job in jobs]


# a figure's expected drawing time in units of one loop's plant chart (measured on
# qftex15: a loop's bounds 6, a matrix of closed-loop entries 4 and a step matrix 3
# such units): only their ratios matter, to split the figures between processes
_COST = {"bounds": 6.0, "plants": 1.0, "matrix": 4.0, "steps": 3.0}


def _figure_jobs(problem: MultiLoopProblem, report: MultiLoopReport,
                 design: MultiDesign | None) -> list[tuple[str, object, str]]:
    """The figures of :func:`save_multiloop_figures` as (kind, what, file name), in the
    order report.md lists them."""
    jobs: list[tuple[str, object, str]] = []
    if design is not None:
        jobs += [("bounds", k, f"nichols_{label.replace(' ', '')}.png")
                 for k, label in enumerate(problem.loop_labels)]
    jobs += [("plants", k, f"nichols_{label.replace(' ', '')}_plants.png")
             for k, label in enumerate(problem.loop_labels)]
    keys = list(dict.fromkeys(sp.matrix for sp in problem.specs))
    if problem.cascade is not None:  # scalar quantities: one figure, a subplot each
        jobs.append(("matrix", tuple(keys), "closed_loop.png"))
    else:
        jobs += [("matrix", key, f"closed_loop_{key.lower()}.png") for key in keys]
    if report.steps is not None:
        jobs += [("steps", group, f"steps_{group}.png") for group in _GROUPS]
    return jobs


def _workers(n_jobs: int, n_figures: int) -> int:
    import os

    cores = os.cpu_count() or 1
    wanted = cores if n_jobs is None or n_jobs < 0 else n_jobs
    # (a process costs its start and the report's transfer: not for a few figures)
    return max(1, min(wanted, cores, n_figures // 2))


def _balanced(jobs: list, workers: int) -> list[list]:
    """``jobs`` split into ``workers`` batches of about equal expected cost (the most
    costly first, each to the batch with the least so far)."""
    batches: list[list] = [[] for _ in range(workers)]
    load = [0.0] * workers
    for job in sorted(jobs, key=lambda j: -_COST[j[0]]):
        i = load.index(min(load))
        batches[i].append(job)
        load[i] += _COST[job[0]]
    return [b for b in batches if b]


def _draw(out: Path, problem: MultiLoopProblem, report: MultiLoopReport,
          design: MultiDesign | None, jobs: list) -> list[Path]:
    """Each job's figure drawn and saved in ``out``; the paths, in ``jobs``' order."""
    paths = []
    for kind, what, name in jobs:
        if kind == "bounds":
            lb = loop_bounds(problem, design, loops=(what,))[0]
            fig = mlplots.plot_loop_bounds(problem, lb, report.omega, design=design.name)
        elif kind == "plants":
            fig = mlplots.plot_loop_nichols(problem, report, what)
        elif kind == "matrix":
            fig = mlplots.plot_matrix(problem, report, list(what) if isinstance(what, tuple)
                                      else what, design=design)
        else:
            what_in = _GROUPS[what]
            fig = mlplots.plot_step_matrix(report, what, title=(
                f"{problem.name} / '{report.design}': unit-step responses to {what_in}; "
                f"nominal plant black, {report.steps.plant_rows.size - 1} more grey"))
        paths.append(_save(fig, Path(out) / name))
    return paths


def _save(fig, path: Path) -> Path:
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    import matplotlib.pyplot as plt

    plt.close(fig)
    return path


def multiloop_markdown(problem: MultiLoopProblem, design: MultiDesign,
                       report: MultiLoopReport, figures: list[Path] = ()) -> str:
    """report.md of a multi-loop check."""
    lines = [f"# qftsynth check: {problem.name} / {design.name}", ""]
    if problem.description:
        lines += [problem.description, ""]
    claim = ("every selected entry of every spec on the dense grid for every verified "
             "plant, on the multi-loop closed loop itself, and every closed loop stable"
             + (", and no worse case found over the parameter box" if report.box else ""))
    lines += ["## Verdict", "", f"**{'CERTIFIED' if report.certified else 'NOT CERTIFIED'}**"
              f": {claim}" + ("." if report.certified else " — does not hold."), ""]
    if not report.certified:
        lines += [f"- {x}" for x in _failures(report)] + [""]
    lines += _design_lines(problem, design, report)
    lines += ["## Specs, entry by entry", "",
              "| spec | entry | constrains | worst excess dB | at ω rad/s | at | held |",
              "|---|---|---|---|---|---|---|"]
    for c, r in zip(report.checks, report.refs, strict=True):
        sp = problem.specs[r.spec]
        where = ", ".join(f"{k}={v:.5g}" for k, v in c.at_parameters.items()
                          if k in {p.name for p in problem.plant.uncertain})
        lines.append(f"| {sp.name} | {r.label} | {sp.meaning} | {fmt_db(c.worst_excess_db)}"
                     f" | {_g(c.at_frequency)} | {where or '—'} | "
                     f"{'yes' if c.passed else '**NO**'} |")
    st = report.stability
    lines += ["", "## Closed-loop stability", "",
              f"- {st.n_unstable} of {report.n_plants} verified plants unstable; largest "
              f"eigenvalue real part {float(np.max(st.max_pole_real)):.4g} 1/s",
              f"- {st.note}", ""]
    if report.box is not None:
        lines += ["## Over the parameter box", "", *[f"- {x}" for x in report.box.lines()],
                  f"- method: {report.box.method} ({report.box.seconds:.1f} s)", ""]
    lines += ["## Verification set", "", f"- {report.sampling}",
              f"- {report.omega.size} frequencies, {report.omega.min():.4g} … "
              f"{report.omega.max():.4g} rad/s", ""]
    if report.notes:
        lines += ["## Notes", "", *[f"- {n}" for n in report.notes], ""]
    if figures:
        lines += ["## Figures", ""]
        for f in figures:
            lines += [f"![{f.stem}]({f.name})", "", _caption(problem, f.stem), ""]
    return "\n".join(lines)


def _caption(problem: MultiLoopProblem, stem: str) -> str:
    """What a figure of :func:`save_multiloop_figures` shows (from its file name)."""
    labels = {label.replace(" ", ""): label for label in problem.loop_labels}
    if stem.startswith("nichols_"):
        key = stem[len("nichols_"):]
        if key.endswith("_plants"):
            label = labels.get(key[:-len("_plants")], key)
            return (f"{label}: its loop with the other loop(s) closed for the kept plants "
                    "(grey) and the nominal (black), against the contours of its own |S| "
                    "and |T| bounds.")
        return (f"{labels.get(key, key)}: the QFT bounds of every spec entry at the design "
                "frequencies with the other loop(s) fixed at this design, and the nominal "
                "loop; each point must lie outside the bound of its ω.")
    if stem.startswith("closed_loop"):
        return ("Each entry's magnitude over the verified plants (band) against the bounds "
                "of its specs (dashed); ▼ marks the worst excess.")
    group = stem[len("steps_"):]
    return (f"Unit-step responses of the plant outputs y and the controls u to "
            f"{_GROUPS.get(group, group)}.")


def _design_lines(problem: MultiLoopProblem, design: MultiDesign, report: MultiLoopReport
                  ) -> list[str]:
    lines = ["## Design", ""]
    for label, g, khf in zip(problem.loop_labels, design.controllers, report.khf_db,
                             strict=True):
        lines.append(f"- {label}: g = {g.describe()}; khf = {g.gain:.6g} ({khf:.2f} dB)")
    lines.append(f"- sum of the loops' khf: {sum(report.khf_db):.2f} dB")
    if design.prefilters is not None:
        for loop, f in zip(problem.tracking_loops, design.prefilters, strict=True):
            lines.append(f"- prefilter of reference {loop + 1}: f = {f.describe()}")
    if design.loop_order is not None:
        order = ", ".join(problem.loop_labels[i] for i in design.loop_order)
        lines.append(f"- loops designed in the order: {order}")
    return lines + [""]


def _failures(report: MultiLoopReport) -> list[str]:
    out = []
    for c in report.checks:
        if not c.passed:
            where = ", ".join(f"{k}={v:.5g}" for k, v in c.at_parameters.items())
            out.append(f"{c.spec}: {fmt_db(c.worst_excess_db)} dB above its bound at ω = "
                       f"{_g(c.at_frequency)} rad/s ({where})")
    st = report.stability
    if not st.stable:
        worst = int(np.argmax(st.max_pole_real))
        out.append(f"{st.n_unstable} of {report.n_plants} closed loops unstable (largest "
                   f"eigenvalue real part {st.max_pole_real[worst]:.4g} 1/s at "
                   f"{report.parameters_at(worst)})")
    if report.box is not None:
        out += [f"over the box: {c.spec} {c.excess_db:+.4f} dB at ω = {_g(c.omega)} rad/s "
                f"({c.parameters})" for c in report.box.specs if not c.held]
        p = report.box.poles
        if p is not None and not p.stable:
            out.append(f"over the box: a closed-loop pole at {p.pole.real:.4g}"
                       f"{p.pole.imag:+.4g}j ({p.parameters})")
    return out


def _g(x: float) -> str:
    return "" if x is None or not math.isfinite(x) else f"{x:.4g}"

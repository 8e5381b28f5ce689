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
                          report: MultiLoopReport) -> list[Path]:
    """report.md, check.json (the design.json form of CONTRACT §8 with the certificate)
    and the figures, in ``out``."""
    out.mkdir(parents=True, exist_ok=True)
    figures = save_multiloop_figures(out, problem, report, design)
    (out / "report.md").write_text(multiloop_markdown(problem, design, report, figures))
    (out / "check.json").write_text(json.dumps(jsonable(design.to_dict(report)), indent=2)
                                    + "\n")
    return [out / "report.md", out / "check.json", *figures]


def save_multiloop_figures(out: Path, problem: MultiLoopProblem, report: MultiLoopReport,
                           design: MultiDesign | None = None) -> list[Path]:
    """The figures of a multi-loop check in ``out``: with ``design``, per loop its QFT
    bounds at the design frequencies with every other loop fixed at the design and
    its nominal loop (``nichols_<loop>.png``); per loop its loops over the plants
    against its own |S|, |T| contours (``nichols_<loop>_plants.png``); per
    closed-loop matrix its entries against their bounds; the step responses to the
    references, the output and the input disturbances."""
    paths = []
    if design is not None:
        for lb in loop_bounds(problem, design):
            fig = mlplots.plot_loop_bounds(problem, lb, report.omega, design=design.name)
            paths.append(_save(fig, out / f"nichols_{lb.label.replace(' ', '')}.png"))
    for loop, label in enumerate(problem.loop_labels):
        fig = mlplots.plot_loop_nichols(problem, report, loop)
        paths.append(_save(fig, out / f"nichols_{label.replace(' ', '')}_plants.png"))
    keys = list(dict.fromkeys(sp.matrix for sp in problem.specs))
    if problem.cascade is not None:  # scalar quantities: one figure, a subplot each
        paths.append(_save(mlplots.plot_matrix(problem, report, keys, design=design),
                           out / "closed_loop.png"))
    for key in keys if problem.cascade is None else ():
        fig = mlplots.plot_matrix(problem, report, key, design=design)
        paths.append(_save(fig, out / f"closed_loop_{key.lower()}.png"))
    if report.steps is not None:
        for group, what in _GROUPS.items():
            fig = mlplots.plot_step_matrix(report, group, title=(
                f"{problem.name} / '{report.design}': unit-step responses to {what}; "
                f"nominal plant black, {report.steps.plant_rows.size - 1} more grey"))
            paths.append(_save(fig, out / f"steps_{group}.png"))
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

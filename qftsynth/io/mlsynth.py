"""The result of a multi-loop synthesis on disk: design.json (CONTRACT §8), report.md
(the loop order and why, each loop's design and khf, what each spec entry became
for the loop that was designed with it, the redesigns, then the certificate on
the multi-loop closed loop) and the figures of the multi-loop check.

Takes: MultiLoopProblem and MultiSynthesis.  Writes: files in an output folder;
returns the paths written.
"""

from __future__ import annotations

from pathlib import Path

from ..model.multiloop import MultiLoopProblem
from ..synthesis.multiloop import MultiSynthesis
from .mlreport import multiloop_markdown, save_multiloop_figures

__all__ = ["write_multiloop_synthesis", "synthesis_lines"]


def write_multiloop_synthesis(out: Path, problem: MultiLoopProblem, result: MultiSynthesis,
                              n_jobs: int = 1) -> list[Path]:
    """design.json, report.md and the figures in ``out`` (drawn on ``n_jobs`` processes:
    :func:`~qftsynth.io.mlreport.save_multiloop_figures`)."""
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    result.design.save(out / "design.json", result.report)
    figures = save_multiloop_figures(out, problem, result.report, result.design,
                                     n_jobs=n_jobs)
    check = multiloop_markdown(problem, result.design, result.report, figures).splitlines()
    body = ["## The certificate: the multi-loop closed loop itself" if i == 0 else
            ("#" + line if line.startswith("## ") else line) for i, line in enumerate(check)]
    text = [f"# qftsynth synth: {problem.name}", "", *synthesis_lines(problem, result), "",
            *body]
    (out / "report.md").write_text("\n".join(text) + "\n")
    return [out / "design.json", out / "report.md", *figures]


def synthesis_lines(problem: MultiLoopProblem, result: MultiSynthesis) -> list[str]:
    """report.md's synthesis section."""
    labels = problem.loop_labels
    order = ", ".join(labels[i] for i in result.loop_order)
    method = ("sequential loop closing with a diagonal controller"
              if result.method == "sequential" else f"cascade, {result.method}")
    lines = ["## Synthesis", "",
             f"- method: {method} (each loop a SISO synthesis on its equivalent plant; "
             "the certificate on the multi-loop closed loop)",
             f"- loop order: {order} — {result.order_reason}",
             f"- verdict: **{'CERTIFIED' if result.certified else 'NOT CERTIFIED'}**; sum of "
             f"the loops' khf {sum(result.khf_db):.2f} dB "
             f"({' + '.join(f'{x:.2f}' for x in result.khf_db)})", ""]
    lines += ["| loop | designed | controller | khf dB | structure | on its own bounds |",
              "|---|---|---|---|---|---|"]
    for pos, lp in enumerate(result.loops):
        g = result.design.controllers[lp.loop]
        lines.append(f"| {labels[lp.loop]} | {pos + 1} | {g.describe()} | "
                     f"{result.design.khf_db[lp.loop]:.2f} | "
                     f"{lp.synthesis.structure.describe()} | "
                     f"{'certified' if lp.certified else '**not certified**'} |")
    if result.design.prefilters is not None:
        lines.append("")
        for loop, f in zip(problem.tracking_loops, result.design.prefilters, strict=True):
            lines.append(f"- prefilter of reference {loop + 1}: f = {f.describe()}")
    for lp in result.loops:
        lines += ["", f"### {labels[lp.loop]}: its specs", ""]
        lines += [f"- {x}" for x in lp.lines]
        if lp.attempt_db:
            lines.append(f"- designed with its bounds {lp.attempt_db:g} dB tighter (more "
                         "margin for the loops after it)")
    if result.notes:
        lines += ["", "### Redesigns", "", *[f"- {n}" for n in result.notes]]
    if result.diagnosis:
        lines += ["", "### Diagnosis", "", *[f"- {d}" for d in result.diagnosis]]
    return lines

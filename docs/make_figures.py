"""The figures of docs/qft.md, from shipped examples and their hand designs.

    python docs/make_figures.py            # writes docs/figures/*.png, prints what they show

Deterministic (hand designs, seeded samples); about a minute on two cores.
"""

from __future__ import annotations

from pathlib import Path

import matplotlib

matplotlib.use("Agg")

import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

import qftsynth as qs  # noqa: E402
from qftsynth.io import plots, timeplots  # noqa: E402
from qftsynth.io.report import (
    disturbance_responses,  # noqa: E402
    tracking_model_steps,
)

ROOT = Path(__file__).resolve().parents[1]
OUT = ROOT / "docs" / "figures"


def save(fig, name: str) -> None:
    fig.tight_layout()
    fig.savefig(OUT / name, dpi=100)
    plt.close(fig)
    print(f"wrote docs/figures/{name}")


def hand(problem: qs.Problem, name: str) -> qs.Design:
    h = problem.hand_design(name)
    return qs.Design(h.controller, h.prefilter, problem=problem.name, name=name)


def loop(problem: qs.Problem, design: qs.Design, omega: np.ndarray):
    p0 = problem.plant.response(problem.plant.nominal_values()[None, :], omega).value[0]
    return (omega, *plots.nominal_loop(p0, design.controller_zpk, omega))


def toolbox_2() -> None:
    problem = qs.load_spec(ROOT / "examples" / "toolbox_2.toml")
    tpl = qs.templates(problem)
    bnd = qs.bounds(problem, tpl)
    print(f"toolbox-2: {tpl.n_plants} template plants ({tpl.sampling}) at "
          f"{', '.join(f'{w:g}' for w in tpl.omega)} rad/s")

    fig, ax = plt.subplots(figsize=(8, 6))
    plots.plot_templates(tpl, ax=ax, title="toolbox-2: plant templates, P(jω) for every "
                         "sampled plant")
    save(fig, "templates.png")

    for spec in bnd.spec_names:
        fig, ax = plt.subplots(figsize=(9, 6.5))
        plots.plot_nichols(bnd, spec=spec, ax=ax, title=f"toolbox-2: the {spec} bounds")
        save(fig, f"bounds_{spec}.png")

    design = hand(problem, "manual")
    report = qs.verify(problem, design)
    for c in report.checks:
        print(f"toolbox-2 manual: {c.spec} worst excess {c.worst_excess_db:+.3g} dB at "
              f"{c.at_frequency:.4g} rad/s")
    print(f"toolbox-2 manual: {report.n_unstable} of {report.n_plants} closed loops unstable; "
          f"certified: {report.certified}")
    fig, ax = plt.subplots(figsize=(9.5, 7))
    plots.plot_nichols(bnd, loop=loop(problem, design, report.omega), ax=ax,
                       given_omega=problem.design_omega,
                       title="toolbox-2: every bound and the manual design's loop L0")
    save(fig, "nichols_loop.png")

    fig, (ax, exc) = plt.subplots(2, 1, figsize=(9, 6.5), sharex=True,
                                  gridspec_kw={"height_ratios": [2.2, 1]})
    plots.plot_closed_loop(report, "tracking", ax=ax, excess_ax=exc)
    save(fig, "closed_loop_tracking.png")

    fig, axes = plt.subplots(2, 1, figsize=(9, 6.5), sharex=True)
    timeplots.plot_steps(report, axes=axes, targets=tracking_model_steps(problem, report))
    save(fig, "step_responses.png")


def toolbox_1() -> None:
    problem = qs.load_spec(ROOT / "examples" / "toolbox_1.toml")
    design = hand(problem, "manual")
    report = qs.verify(problem, design, box_search=False)
    responses = disturbance_responses(problem, design, report)
    fig, axes = plt.subplots(len(responses), 1, figsize=(9, 6), squeeze=False)
    timeplots.plot_disturbance_steps(responses, axes=list(axes[:, 0]),
                                     title="toolbox-1, manual design: a unit step disturbance")
    save(fig, "disturbance_responses.png")


if __name__ == "__main__":
    OUT.mkdir(parents=True, exist_ok=True)
    toolbox_2()
    toolbox_1()

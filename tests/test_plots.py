"""Figures (qftsynth.io.plots, qftsynth.io.timeplots) and the figure-writing parts of
qftsynth.io.report.

Small problems (3 points per parameter, a coarse phase grid, a few verified
plants) keep this fast; what is checked is what a reader of the figures
relies on: few labelled bounds with a colour bar when many were computed,
bound contours that agree with the bounds, labels that do not overlap,
y-ranges from the data near the limits, and a time response for every problem.
"""

from __future__ import annotations

from pathlib import Path

import matplotlib

matplotlib.use("Agg")

import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
import pytest  # noqa: E402

import qftsynth as qs  # noqa: E402
from qftsynth.io import plots, timeplots  # noqa: E402
from qftsynth.io.report import (
    design_frequency_lines,
    disturbance_responses,
    save_figures,
    template_text,
    tracking_model_steps,
)

EXAMPLES = Path(__file__).resolve().parents[1] / "examples"


def _case(name: str, n_omega: int = 14):
    problem = qs.load_spec(EXAMPLES / name)
    omega = np.union1d(problem.design_omega,
                       np.logspace(np.log10(problem.design_omega.min()),
                                   np.log10(problem.design_omega.max()), n_omega))
    tpl = qs.templates(problem, omega, sampling=qs.Sampling("grid", 3))
    bnd = qs.bounds(problem, tpl, n_phase=180)
    hand = problem.hand_design("manual")
    design = qs.Design(hand.controller, hand.prefilter, problem=problem.name, name="manual")
    report = qs.verify(problem, design, values=tpl.parameters)
    return problem, tpl, bnd, design, report


@pytest.fixture(scope="module")
def toolbox_1():
    return _case("toolbox_1.toml")


@pytest.fixture(scope="module")
def toolbox_2():
    return _case("toolbox_2.toml", n_omega=6)


def _loop(problem, design, omega):
    p0 = problem.plant.response(problem.plant.nominal_values()[None, :], omega).value[0]
    return (omega, *plots.nominal_loop(p0, design.controller_zpk, omega))


def _overlaps(texts) -> list[tuple[str, str]]:
    fig = texts[0].figure
    fig.canvas.draw()
    boxes = [(t.get_text(), t.get_window_extent()) for t in texts]
    return [(a, b) for i, (a, ba) in enumerate(boxes) for b, bb in boxes[i + 1:]
            if ba.overlaps(bb)]


def test_pick_frequencies_given_first_then_binding():
    omega = np.logspace(-1, 3, 33)
    given = [omega[0], omega[8], omega[16]]
    margin = np.full(omega.size, 10.0)
    margin[[1, 30]] = [0.01, 0.02]  # index 1 sits next to a given one (factor 1.33)
    idx, reason = plots.pick_frequencies(omega, given=given, margin_db=margin, max_shown=8)
    assert idx.size <= 8
    assert {0, 8, 16, 30} <= set(idx.tolist())
    assert 1 not in idx  # a bound next to one already drawn is skipped
    assert "given in the spec" in reason and "least margin from its bound" in reason
    assert reason.startswith(f"bounds at {idx.size} of 33")
    # few frequencies: every one, no caption
    idx, reason = plots.pick_frequencies(omega[:5])
    assert idx.tolist() == [0, 1, 2, 3, 4] and reason == ""


def test_bound_distance_grid_agrees_with_the_bounds(toolbox_1):
    _, _, bnd, _, _ = toolbox_1
    mag = np.linspace(-60, 60, 241)
    for j in range(bnd.omega.size):
        d = plots.bound_distance_grid(bnd.forbidden[j], mag)
        exact = bnd.margin_db(j, mag[None, :], bnd.phase_deg[:, None], by_index=True)
        clear = np.abs(exact) > 0.3
        assert np.array_equal(d[clear] > 0, exact[clear] > 0)


def test_nichols_many_frequencies_is_readable(toolbox_1):
    problem, _, bnd, design, report = toolbox_1
    assert bnd.omega.size > 12
    fig, ax = plt.subplots(figsize=(10, 7))
    plots.plot_nichols(bnd, loop=_loop(problem, design, report.omega), ax=ax,
                       given_omega=problem.design_omega)
    legend = ax.get_legend()
    assert len(legend.get_texts()) <= 6  # kinds of line, not one entry per ω
    labels = [t for t in ax.texts if t.get_text().startswith("ω=")]
    assert 1 <= len(labels) <= 8
    for w in problem.design_omega:  # every given frequency is drawn and labelled
        assert f"ω={w:.4g}" in {t.get_text() for t in labels}
    assert f"of {bnd.omega.size} design frequencies" in ax.get_title()
    colorbar = [a for a in fig.axes if a is not ax]
    assert len(colorbar) == 1
    ticks = {t.get_text() for t in colorbar[0].get_yticklabels()}
    assert {f"{w:.4g}" for w in problem.design_omega} <= ticks
    m_labels = [t for t in ax.texts if t.get_text().endswith(" dB")]
    assert len(m_labels) >= 6
    assert not _overlaps(m_labels + labels)
    lo, hi = ax.get_ylim()
    assert lo > -100 and hi < 120
    plt.close(fig)


def test_nichols_hatches_the_forbidden_side(toolbox_1):
    """Along every drawn bound a hatched strip on its forbidden side (inside the
    forbidden set, in the bound's colour), and the legend says so."""
    _, _, bnd, _, _ = toolbox_1
    fig, ax = plt.subplots(figsize=(10, 7))
    plots.plot_nichols(bnd, ax=ax)
    labels = [t.get_text() for t in ax.get_legend().get_texts()]
    assert any(s.startswith("hatched: forbidden") for s in labels)
    hatched = [c for c in ax.collections if list(getattr(c, "hatches", [None])) == ["////"]]
    hex_ = matplotlib.colors.to_hex
    drawn = {hex_(t.get_color()): float(t.get_text()[2:]) for t in ax.texts
             if t.get_text().startswith("ω=")}
    assert len(hatched) == len(drawn) >= 4
    assert {hex_(c.get_edgecolor()[0]) for c in hatched} == set(drawn)  # the bound's colour
    lo, hi = ax.get_ylim()
    for cs in hatched:
        j = int(np.argmin(np.abs(bnd.omega - drawn[hex_(cs.get_edgecolor()[0])])))
        verts = np.concatenate([p.vertices for p in cs.get_paths()])
        verts = verts[(verts[:, 1] > lo + 1) & (verts[:, 1] < hi - 1)]
        assert verts.size
        node = np.argmin(np.abs(((verts[:, :1] - bnd.phase_deg[None, :]) + 180) % 360 - 180),
                         axis=1)
        d = np.array([plots.bound_distance_grid(bnd.forbidden[j][[k]], np.array([m]))[0, 0]
                      for k, m in zip(node, verts[:, 1], strict=True)])
        # on the bound or inside the forbidden set (the phase grid's resolution aside)
        assert np.mean(d <= 0.5) > 0.95
    plt.close(fig)


def test_nichols_without_loop_and_per_spec(toolbox_1):
    _, _, bnd, _, _ = toolbox_1
    for spec in (None, *bnd.spec_names):
        fig, ax = plt.subplots()
        plots.plot_nichols(bnd, spec=spec, ax=ax, colorbar=False)
        assert ax.get_xlim() == (-360.0, 0.0)
        plt.close(fig)


def test_templates_figure(toolbox_1):
    """Each template outlined in a colour of its own around all of its points, its
    ω labelled at its nominal point: overlapping templates stay apart."""
    from matplotlib.patches import PathPatch

    problem, tpl, _, _, _ = toolbox_1
    fig, ax = plt.subplots()
    plots.plot_templates(tpl, ax=ax, given_omega=problem.design_omega)
    shown = [t.get_text() for t in ax.texts]
    assert sorted(shown) == sorted(f"ω={w:.4g}" for w in problem.design_omega)
    assert len(ax.get_legend().get_texts()) == 3
    outlines = [p for p in ax.patches if isinstance(p, PathPatch)
                and p.get_facecolor()[3] == 0.0]
    assert len(outlines) == len(problem.design_omega)
    edge = [matplotlib.colors.to_hex(p.get_edgecolor()) for p in outlines]
    assert len(set(edge)) == len(edge)  # one colour per frequency
    mag, ph = tpl.mag_db(), tpl.phase_deg()
    fig.canvas.draw()
    for p, w in zip(outlines, sorted(problem.design_omega), strict=True):
        j = int(np.argmin(np.abs(tpl.omega - w)))
        path = p.get_path()
        pts = np.column_stack([ph[:, j], mag[:, j]])
        # every sample inside its template's outline, or on it
        inside = path.contains_points(pts) | (_distance_to_path(pts, path) < 1e-6)
        assert inside.all(), w
        label = next(t for t in ax.texts if t.get_text() == f"ω={w:.4g}")
        assert label.xy == pytest.approx((ph[tpl.nominal_index, j], mag[tpl.nominal_index, j]))
    plt.close(fig)


def _distance_to_path(pts: np.ndarray, path) -> np.ndarray:
    """Distance of each point to the nearest segment of a path's polygons."""
    out = np.full(len(pts), np.inf)
    for poly in path.to_polygons(closed_only=True):
        a, b = poly[:-1], poly[1:]
        ab = b - a
        t = np.clip(np.einsum("pki,ki->pk", pts[:, None, :] - a[None], ab) /
                    np.maximum(np.einsum("ki,ki->k", ab, ab), 1e-300), 0.0, 1.0)
        near = a[None] + t[..., None] * ab[None]
        out = np.minimum(out, np.linalg.norm(pts[:, None, :] - near, axis=2).min(axis=1))
    return out


def test_alpha_hull_keeps_a_notch_and_joins_a_gap():
    # an L of grid points: the notch stays out
    g = np.array([(x, y) for x in range(11) for y in range(11) if x <= 3 or y <= 3], float)
    (loop,) = plots._alpha_hull(g[:, 0] / 10, g[:, 1] / 10)
    area = 0.5 * abs(np.dot(loop[:, 0], np.roll(loop[:, 1], 1)) -
                     np.dot(loop[:, 1], np.roll(loop[:, 0], 1)))
    # the L's area 0.51, a corner triangle or two more; not the convex hull's 0.755
    assert 0.51 - 1e-9 <= area < 0.6
    # two columns of points far apart (a grid in a parameter whose phase is
    # nonlinear): one region, as the image of a parameter box is
    cols = np.array([(x, y) for x in (0.0, 0.4, 0.45, 0.5) for y in np.linspace(0, 1, 21)])
    assert len(plots._alpha_hull(cols[:, 0], cols[:, 1])) == 1
    assert plots._alpha_hull(np.arange(5.0), 2 * np.arange(5.0)) == []  # collinear


def test_closed_loop_range_from_the_data(toolbox_1):
    _, _, _, _, report = toolbox_1
    for c in report.checks:
        fig, (ax, exc) = plt.subplots(2, 1)
        plots.plot_closed_loop(report, c.spec, ax=ax, excess_ax=exc)
        env = report.envelopes[c.spec]
        bound_db = 20 * np.log10(env["bound"][env["active"]])
        lo, hi = ax.get_ylim()
        assert lo >= bound_db.min() - 31 and lo > -100  # not down to -120 dB
        assert hi >= bound_db.max()
        labels = {t.get_text() for t in ax.get_legend().get_texts()}
        assert any("envelope" in s for s in labels) and any("bound" in s for s in labels)
        e_lo, e_hi = exc.get_ylim()
        assert e_lo <= c.worst_excess_db <= e_hi and e_hi >= 0
        plt.close(fig)


def test_plots_names_the_time_response_figures_too():
    """docs/api.md calls plot_steps and plot_disturbance_steps from qftsynth.io.plots."""
    assert plots.plot_steps is timeplots.plot_steps
    assert plots.plot_disturbance_steps is timeplots.plot_disturbance_steps
    assert {"plot_steps", "plot_disturbance_steps"} <= set(plots.__all__)


def test_step_figure_explains_every_line(toolbox_2):
    problem, _, _, _, report = toolbox_2
    targets = tracking_model_steps(problem, report)
    assert len(targets) == 2
    fig, axes = plt.subplots(2, 1)
    timeplots.plot_steps(report, axes=axes, targets=targets)
    labels = [t.get_text() for t in axes[0].get_legend().get_texts()]
    assert labels[0] == "nominal plant"
    assert any("stable plants" in s for s in labels)
    assert any("settling band" in s for s in labels)
    assert sum("tracking model" in s for s in labels) == 2
    assert not any(s == "+20 %" for s in labels)
    plt.close(fig)


def test_every_problem_gets_a_time_response(toolbox_1, toolbox_2, tmp_path):
    # disturbance-only: the responses to a disturbance step
    problem, tpl, bnd, design, report = toolbox_1
    assert report.step is None
    responses = disturbance_responses(problem, design, report)
    assert [r["label"].split(" (")[0] for r in responses] == ["output disturbance",
                                                                "input disturbance"]
    for r in responses:
        assert r["y"].shape[1] == r["t"].size and np.all(np.isfinite(r["y"]))
        # a disturbance step at the output starts at 1 (L strictly proper)
    assert responses[0]["y"][0, 0] == pytest.approx(1.0)
    paths = save_figures(tmp_path, problem, design, report, bnd, tpl)
    assert "disturbance_responses.png" in {p.name for p in paths}
    # tracking: the step responses
    problem, tpl, bnd, design, report = toolbox_2
    (tmp_path / "t2").mkdir()
    paths = save_figures(tmp_path / "t2", problem, design, report, bnd, tpl)
    assert "step_responses.png" in {p.name for p in paths}
    plt.close("all")


def test_stability_only_problem_gets_the_output_disturbance(toolbox_1):
    problem, _, _, design, report = toolbox_1
    from dataclasses import replace

    only = replace(problem, specs=(problem.specs[0],))
    assert only.specs[0].kind == "stability"
    responses = disturbance_responses(only, design, report)
    assert len(responses) == 1 and responses[0]["label"].startswith("output disturbance")


def test_design_frequency_lines_say_given_added_refined():
    problem = qs.load_spec(EXAMPLES / "toolbox_1.toml")
    extra = {"design_frequencies_given": [0.1, 5.0, 10.0, 100.0],
             "design_frequencies_added": {"8 per decade over the check range": [1.0, 1000.0]}}
    lines = design_frequency_lines(problem, extra, np.array([0.1, 1, 5, 10, 100, 213.6, 1000]))
    text = "\n".join(lines)
    assert "bounds at 7 frequencies" in text
    assert "given in the spec ([frequencies] design): 4 (0.1, 5, 10, 100)" in text
    assert "8 per decade over the check range: 2 (1, 1000)" in text
    assert "refinement rounds, where the dense check failed: 1 (213.6)" in text
    assert "after refinement" not in text
    lines = design_frequency_lines(problem, extra, np.array([0.1, 1, 5, 10, 100, 1000]))
    assert lines[-1].endswith("added by the refinement rounds: none")


def test_template_text_names_the_spec_sampling(toolbox_1):
    problem = qs.load_spec(EXAMPLES / "toolbox_1.toml")
    values = qs.templates(problem).parameters
    tpl = qs.templates(problem, problem.design_omega, values=values)
    line, title = template_text(problem, tpl)
    assert "given samples" not in line + title
    assert line == "1000 plants (grid, 10 points per uncertain parameter)"
    more = qs.templates(problem, problem.design_omega,
                        values=np.vstack([values, values[:2] * 1.01]))
    line, _ = template_text(problem, more)
    assert line.endswith("plus 2 plants added by refinement rounds)")


def test_search_lines_count_what_ran():
    from types import SimpleNamespace

    from qftsynth.io.report import search_lines

    problem = qs.load_spec(EXAMPLES / "toolbox_1.toml")
    extra = {"global_stage": [{"screened": 4096, "feasible": 46, "best_db": 110.29,
                               "seconds": 17.5}],
             "time_limit_s": 300.0, "cut_short": ["polish"]}
    result = SimpleNamespace(design=SimpleNamespace(extra=extra),
                             rounds=[{"starts": 3}, {"starts": 7}, {"starts": 7}],
                             solver={"starts": 17, "feasible": 13, "iterations": 1382})
    text = "\n".join(search_lines(problem, result))
    assert ("(NLP starts): 17 in 3 bound rounds (3, 7, 7; see the table), of which 13 met "
            "the bounds") in text
    # toolbox_1 asks |S(0)| < 1 with a finite L(0): one sign only, and why
    assert "controller sign searched: sign +1" in text
    assert "4096 root sets screened, 46 with a stabilizing gain that meets the bounds" in text
    assert "time limit 300 s: cut short: polish" in text
    result.rounds = []
    assert "no search" in search_lines(problem, result)[0]


@pytest.fixture(scope="module")
def step_targets(tmp_path_factory):
    """toolbox-2 with step targets (overshoot 5 %, settling 1.9 s, rise 0.6 s) instead
    of its tracking models; the manual design's family settles in 1.97 s at worst."""
    text = (EXAMPLES / "toolbox_2.toml").read_text().replace(
        "upper = { num = [0.6584, 19.752], den = [1, 4, 19.752] }\n"
        "lower = { num = [120], den = [1, 17, 82, 120] }",
        "step = { overshoot = 0.05, settling_time = 1.9, rise_time = 0.6 }")
    spec = tmp_path_factory.mktemp("steps") / "toolbox_2_step.toml"
    spec.write_text(text)
    problem = qs.load_spec(spec)
    from qftsynth.model.design import hand_design
    from qftsynth.model.plant import sample_parameters

    design = hand_design(problem, "manual")
    values = sample_parameters(problem.plant.parameters, "grid", 4)
    return problem, qs.verify(problem, design, values=values)


def _line_colors(ax) -> set:
    return {matplotlib.colors.to_hex(line.get_color()) for line in ax.get_lines()}


@pytest.mark.parametrize("kept", [True, False], ids=["worst_curves", "drawn_curves"])
def test_step_figure_marks_the_worst_plant_of_each_target(step_targets, kept):
    """Each target's worst plant in a colour and legend entry of its own; the band from
    the deadline on; a zoom where a miss of a few per cent of the deadline shows."""
    from dataclasses import replace

    problem, report = step_targets
    if not kept:  # as a Report without StepSummary.worst_curves: the worst drawn curve
        report = replace(report, step=replace(report.step, worst_curves=None))
    axes = timeplots.plot_steps(report, targets=tracking_model_steps(problem, report))
    assert len(axes) == 3
    ax_y, ax_u, zoom = axes
    labels = [t.get_text() for t in ax_y.get_legend().get_texts()]
    worst = {k: next(s for s in labels if s.startswith(f"worst {k}"))
             for k in ("overshoot", "settling time", "10–90 % rise time")}
    assert "(target 1.9 s)" in worst["settling time"] and "k=" in worst["settling time"]
    assert any("required from the settling deadline 1.9 s on" in s for s in labels)
    assert any("overshoot limit 5 %: forbidden" in s for s in labels)
    colors = {matplotlib.colors.to_hex(c) for c, _, _ in timeplots._WORST_STYLE.values()}
    assert colors <= _line_colors(ax_y) and len(colors) == 3
    # the zoom: around the deadline and the worst settling time, y/y(∞) near the band
    check = next(c for c in report.step_checks if c.kind == "step_settling_time")
    t0, t1 = zoom.get_xlim()
    assert t0 < check.target < check.value < t1
    assert (check.value - check.target) / (t1 - t0) > 0.03  # a 4 % miss: visible
    lo, hi = zoom.get_ylim()
    band = report.step.settling_band
    assert lo < 1 - band and hi > 1 + band and hi - lo <= 16 * band + 1e-12
    assert "after the deadline (a miss)" in zoom.get_title()
    assert colors <= _line_colors(zoom)
    plt.close(ax_y.figure)


def test_step_figure_with_given_axes_gets_its_zoom(step_targets):
    problem, report = step_targets
    fig, axes = plt.subplots(2, 1, figsize=(9, 6), sharex=True)
    out = timeplots.plot_steps(report, axes=axes)
    assert len(out) == 3 and out[2].figure is fig
    assert fig.get_size_inches()[1] == pytest.approx(9.0)
    fig.tight_layout()
    plt.close(fig)


def test_step_figure_of_an_unsettled_worst_plant_names_the_window(step_targets):
    from dataclasses import replace

    problem, report = step_targets
    st = report.step
    settling = st.settling_time.copy()
    settling[2] = np.inf
    worst = dict(st.worst_curves or {})
    worst.pop("step_settling_time", None)
    late = replace(report, step=replace(st, settling_time=settling, worst_curves=worst))
    axes = timeplots.plot_steps(late)
    labels = [t.get_text() for t in axes[0].get_legend().get_texts()]
    text = next(s for s in labels if s.startswith("worst settling time"))
    assert f"not settled within the 0 … {st.t[-1]:.4g} s window" in text
    assert "inf" not in text
    plt.close(axes[0].figure)

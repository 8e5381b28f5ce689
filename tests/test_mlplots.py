"""Each loop's QFT bounds at a multi-loop design (synthesis/mlbounds.py) and their
Nichols charts (io/mlplots.py): the bound drawn for loop k at a design frequency
against a brute-force evaluation of every spec entry on the 2×2 closed loop."""

from __future__ import annotations

from pathlib import Path

import matplotlib
import numpy as np
import pytest

matplotlib.use("Agg")

import qftsynth as qs  # noqa: E402
from qftsynth.analysis.multiloop import verify_multiloop  # noqa: E402
from qftsynth.io import mlplots  # noqa: E402
from qftsynth.io.mlreport import write_multiloop_check  # noqa: E402
from qftsynth.model.design import multiloop_hand_design  # noqa: E402
from qftsynth.synthesis.mlbounds import LoopBounds, loop_bounds, loop_problem  # noqa: E402

EXAMPLES = Path(__file__).resolve().parents[1] / "examples"


@pytest.fixture(scope="module")
def qftex15():
    """The QFT Toolbox's example 15 with its published design and each loop's bounds."""
    problem = qs.load_spec(EXAMPLES / "qftex15.toml")
    design = multiloop_hand_design(problem, "toolbox")
    return problem, design, loop_bounds(problem, design)


def _closed_loop(p: np.ndarray, g: np.ndarray) -> dict[str, np.ndarray]:
    """S, T, S·P and G·S of plants p (m, n, n) under diag(g) (n,), by numpy solve: the
    obvious evaluation, independent of the equivalent plants and of the bounds."""
    eye = np.eye(g.size)
    big_g = np.diag(g)
    s = np.linalg.solve(eye + p @ big_g, np.broadcast_to(eye, p.shape))
    return {"S": s, "T": eye - s, "SP": s @ p, "GS": big_g @ s}


def _violates(problem, values: np.ndarray, w: float, g: np.ndarray) -> bool:
    """Whether any selected entry of any spec exceeds its bound at ω = w for any of the
    plants ``values`` with diag(g) closed."""
    p = problem.plant.response(values, np.array([w]))[:, 0]
    mats = _closed_loop(p, g)
    for sp in problem.specs:
        if not sp.spec.active(np.array([w]))[0]:
            continue
        bound = float(sp.spec.upper_mag(np.array([w]))[0])
        for i, j in sp.entries:
            if np.any(np.abs(mats[sp.matrix][:, i, j]) > bound):
                return True
    return False


def _forbidden(table: np.ndarray, mag_db: float) -> tuple[bool, float]:
    """Inside one phase node's forbidden intervals (n, 2) [dB], and the distance to the
    nearest edge [dB]."""
    ok = ~np.isnan(table).any(axis=1)  # (an edge may be ±inf)
    lo, hi = table[ok, 0], table[ok, 1]
    inside = bool(np.any((mag_db >= lo) & (mag_db <= hi)))
    edges = np.concatenate([lo, hi])
    return inside, float(np.min(np.abs(edges - mag_db), initial=np.inf))


def _agree(problem, design, lb, omegas, mags_db) -> dict[bool, int]:
    """Every point L = q_k0·g_k (at the phase nodes of a few phases) inside loop k's
    drawn bound violates some spec entry of the closed loop with the other loops at
    ``design`` for some template plant; every point outside violates none. Returns
    how many points of each kind were compared."""
    loop = lb.loop
    tpl, bnd = lb.templates, lb.bounds
    nominal = problem.plant.nominal_values()[None, :]
    seen = {True: 0, False: 0}
    for w in omegas:
        j = int(np.argmin(np.abs(bnd.omega - w)))
        q0 = lb.problem.plant.response(nominal, np.array([w])).value[0, 0]
        g = np.array([c.freqresp(np.array([w]))[0] for c in design.controllers])
        for phase in (-250.0, -180.0, -140.0, -90.0, -30.0):
            node = int(np.argmin(np.abs(bnd.phase_deg - phase)))
            for mag_db in mags_db:
                inside, distance = _forbidden(bnd.forbidden[j, node], mag_db)
                if distance < 0.2:  # the edge itself: rounding decides
                    continue
                ell = 10.0 ** (mag_db / 20.0) * np.exp(1j * np.deg2rad(bnd.phase_deg[node]))
                g[loop] = ell / q0
                assert _violates(problem, tpl.parameters, bnd.omega[j], g) == inside, (
                    f"loop {loop + 1}, ω = {bnd.omega[j]:g}, {bnd.phase_deg[node]:g} deg, "
                    f"{mag_db:g} dB: the bound says {'forbidden' if inside else 'allowed'}")
                seen[inside] += 1
    return seen


@pytest.mark.parametrize("loop", [0, 1])
def test_loop_bounds_agree_with_the_closed_loop_entries(qftex15, loop):
    """A point L = q_k0·g_k inside loop k's forbidden region violates an entry of S on
    the 2×2 closed loop for some template plant (the other loop at the published
    g); a point outside violates none."""
    problem, design, lbs = qftex15
    seen = _agree(problem, design, lbs[loop], (0.1, 5.0, 100.0), np.arange(-20.0, 95.0, 1.5))
    assert seen[True] > 20 and seen[False] > 20


_3X3 = """
name = "small3x3"
[plant]
num = [[["a"], ["0.2"], ["0.1"]], [["0.3"], ["2"], ["0.2"]], [["0.1"], ["0.3"], ["4"]]]
den = ["1", "1"]
[plant.parameters]
a = { min = 1.0, max = 2.0 }
[templates]
points = 4
[frequencies]
design = [0.1, 1, 10]
[[specs]]
type = "output_disturbance"
name = "margin"
bound = 2.0
[[specs]]
type = "output_disturbance"
name = "interaction"
entries = "off_diagonal"
bound = { num = [1, 0], den = [1, 1] }
band = [0.0, 1.0]
[[specs]]
type = "control_effort"
name = "effort"
entries = [[2, 2]]
bound = 20.0
[[specs]]
type = "stability"
name = "coupling"
entries = [[1, 3]]
bound = 0.5
[[controller]]
integrators = 1
[[controller]]
integrators = 1
[[controller]]
integrators = 1
"""


@pytest.mark.parametrize("loop", [0, 1, 2])
def test_loop_bounds_of_a_3x3_agree_with_its_closed_loop(tmp_path, loop):
    """The same on a 3×3 plant with two loops closed around the loop, and entries of
    G·S and T besides S."""
    import control

    (tmp_path / "s.toml").write_text(_3X3)
    problem = qs.load_spec(tmp_path / "s.toml")
    design = qs.MultiDesign.from_tf([control.tf([2.0], [1, 0]), control.tf([1.0], [1, 0]),
                                     control.tf([0.5], [1, 0])], name="i")
    siso = loop_problem(problem, design, loop)  # (loop_bounds' steps, this loop only)
    tpl = qs.templates(siso)
    lb = LoopBounds(loop, problem.loop_labels[loop], siso, tpl,
                    qs.bounds(siso, tpl, n_phase=180), design.controllers[loop])
    assert {sp.kind for sp in lb.problem.specs} >= {"general"}
    seen = _agree(problem, design, lb, (0.1, 1.0, 10.0), np.arange(-40.0, 40.0, 2.0))
    assert seen[True] > 10 and seen[False] > 10


def test_loop_problem_is_the_last_stage_with_every_entry_exact(qftex15):
    problem, design, lbs = qftex15
    assert [lb.label for lb in lbs] == ["loop 1", "loop 2"]
    siso = loop_problem(problem, design, 0)
    kinds = {sp.name: sp.kind for sp in siso.specs}
    # loop 1's own s11 is native; every other entry a general bound on g1
    assert kinds["margin s11"] == "output_disturbance"
    assert kinds["margin s22"] == kinds["interaction s12"] == "general"
    assert len(siso.specs) == sum(len(sp.entries) for sp in problem.specs)
    np.testing.assert_allclose(lbs[0].khf_db, 126.25, atol=0.01)
    # the nominal loop: q_10·g1 with q_1 = p11 − p12·p21·g2/(1 + p22·g2)
    w = np.array([0.3, 3.0, 30.0])
    p = problem.plant.response(problem.plant.nominal_values()[None, :], w)[0]
    g1, g2 = (g.freqresp(w) for g in design.controllers)
    q1 = p[:, 0, 0] - p[:, 0, 1] * p[:, 1, 0] * g2 / (1 + p[:, 1, 1] * g2)
    np.testing.assert_allclose(lbs[0].nominal_loop(w), q1 * g1, rtol=1e-9)


def test_loop_charts_draw_every_loops_bounds(qftex15):
    from matplotlib.contour import ContourSet

    problem, design, lbs = qftex15
    w = np.logspace(-3, 3, 400)
    for lb in lbs:
        fig = mlplots.plot_loop_bounds(problem, lb, w, design=design.name)
        ax = fig.axes[0]
        edges = [c for c in ax.collections if isinstance(c, ContourSet)
                 and list(c.levels) == [0.0]]
        labels = [t.get_text() for t in ax.texts if t.get_text().startswith("ω=")]
        # a bound per design frequency (7 ≤ the 8 drawn at most), each labelled
        assert len(edges) == problem.design_omega.size == len(labels)
        assert f"{lb.label}:" in ax.get_title() and "'toolbox'" in ax.get_title()
        legend = [t.get_text() for t in ax.get_legend().get_texts()]
        k = "₁₂"[lb.loop]
        assert any(t.startswith(f"nominal loop L{k} = q{k}·g{k}") for t in legend)
        fig.clf()


def test_cascade_loop_bounds():
    """The cascade's outer loop on q = g2·p_o/(1 + g2·p_i) with the inner loop closed,
    its inner loop on p_i + g1·p_o: the nominal loops from the column's entries."""
    problem = qs.load_spec(EXAMPLES / "toolbox_cascade.toml")
    design = multiloop_hand_design(problem, "example7")
    outer, inner = loop_bounds(problem, design, n_phase=90)
    assert (outer.label, inner.label) == ("outer", "inner")
    assert outer.bounds.forbidden.shape[:2] == (problem.design_omega.size, 90)
    w = np.array([1.0, 10.0])
    p = problem.plant.response(problem.plant.nominal_values()[None, :], w)[0, :, :, 0]
    g1, g2 = (g.freqresp(w) for g in design.controllers)
    pi, po = p[:, problem.cascade.inner], p[:, problem.cascade.outer]
    np.testing.assert_allclose(outer.nominal_loop(w), g1 * g2 * po / (1 + g2 * pi),
                               rtol=1e-9)
    np.testing.assert_allclose(inner.nominal_loop(w), g2 * (pi + g1 * po), rtol=1e-9)


def test_check_report_links_the_loop_charts(tmp_path, qftex15):
    """check --out's report.md links each loop's bounds chart (the step responses'
    figures are tests/test_multiloop_spec.py's: here without the time domain)."""
    problem, design, _ = qftex15
    values = np.vstack([problem.plant.nominal_values(), [7.0], [8.0]])
    report = verify_multiloop(problem, design, values=values, time_domain=False,
                              omega=np.logspace(-2, 3, 200))
    paths = write_multiloop_check(tmp_path, problem, design, report)
    names = {p.name for p in paths}
    assert {"nichols_loop1.png", "nichols_loop2.png", "nichols_loop1_plants.png",
            "nichols_loop2_plants.png", "closed_loop_s.png"} <= names
    md = (tmp_path / "report.md").read_text()
    for name in names - {"report.md", "check.json"}:
        assert f"]({name})" in md and (tmp_path / name).stat().st_size > 10_000
    assert "loop 2: the QFT bounds of every spec entry at the design frequencies" in md


def test_figures_on_two_processes_are_the_same_files(tmp_path, qftex15):
    """save_multiloop_figures with n_jobs=2 (this process and a joblib worker, the
    figures split by expected cost) writes the files of one process, byte for byte,
    in report.md's order."""
    from qftsynth.io.mlreport import save_multiloop_figures

    problem, design, _ = qftex15
    values = np.vstack([problem.plant.nominal_values(), [7.0]])
    report = verify_multiloop(problem, design, values=values, time_domain=True,
                              omega=np.logspace(-2, 3, 120), box_search=False)
    (tmp_path / "one").mkdir()
    (tmp_path / "two").mkdir()
    # (without the design: no bounds charts, the slowest figures to draw)
    one = save_multiloop_figures(tmp_path / "one", problem, report, n_jobs=1)
    two = save_multiloop_figures(tmp_path / "two", problem, report, n_jobs=2)
    assert [p.name for p in one] == [p.name for p in two]
    assert len(one) == 6  # (2 plant charts, S, 3 step matrices)
    for a, b in zip(one, two, strict=True):
        assert a.read_bytes() == b.read_bytes(), a.name


_TRACKING = """
name = "small2x2-tracking"
[plant]
num = [[["a"], ["0.1"]], [["0.2"], ["2"]]]
den = ["1", "1"]
[plant.parameters]
a = { min = 1.0, max = 2.0 }
[templates]
points = 3
[frequencies]
design = [0.1, 1, 10]
[[specs]]
type = "output_disturbance"
name = "margin"
bound = 2.0
[[specs]]
type = "tracking"
upper = { num = [1.5], den = [1, 1] }
lower = { num = [0.5], den = [1, 2, 1] }
band = [0.0, 1.0]
[[controller]]
integrators = 1
[[controller]]
integrators = 1
"""


def test_tracking_matrix_figure_is_t_times_f(tmp_path):
    """T·F's figure (which the check reads as |T_ij|·|f_j|): T's envelope over the
    plants with column j scaled by |f_j|, against a numpy solve; check --out writes it
    (a tracking spec's figure failed before with KeyError 'TF')."""
    import control

    (tmp_path / "t.toml").write_text(_TRACKING)
    problem = qs.load_spec(tmp_path / "t.toml")
    design = qs.MultiDesign.from_tf([control.tf([10, 10], [1, 0]), control.tf([5, 5], [1, 0])],
                                    [control.tf([1], [0.5, 1]), control.tf([1], [2.0, 1])],
                                    name="pi")
    values = np.array([[1.0], [1.5], [2.0]])
    w = np.logspace(-2, 2, 50)
    report = verify_multiloop(problem, design, values=values, omega=w, time_domain=False)
    hi, lo = mlplots.matrix_envelope(problem, report, "TF", design)
    p = problem.plant.response(values, w)
    g = np.array([c.freqresp(w) for c in design.controllers])
    f = np.abs(np.array([c.freqresp(w) for c in design.prefilters]))
    tf = np.empty((3, w.size, 2, 2))
    for m in range(3):
        for k in range(w.size):
            t = _closed_loop(p[m, k][None], g[:, k])["T"][0]
            tf[m, k] = np.abs(t) * f[None, :, k]
    np.testing.assert_allclose(hi, tf.max(axis=0), rtol=1e-8)
    np.testing.assert_allclose(lo, tf.min(axis=0), rtol=1e-8)
    paths = write_multiloop_check(tmp_path / "o", problem, design, report)
    assert "closed_loop_tf.png" in {x.name for x in paths}

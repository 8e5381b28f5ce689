"""The multi-loop synthesizer (qftsynth.synthesis.multiloop, cascade, mlequivalent,
mlspecs) against independent references:

- the equivalent plant p22e = p22 − p12·p21·g1/(1 + p11·g1) and its closed loop
  against a brute-force numpy solve of the 2×2 closed loop with g1 closed (QFT
  Toolbox example 15's plant, Borghesani, Chait, Yaniv, QFT Toolbox User's Guide
  §5), at a few plants and frequencies;
- the general-form terms of every spec entry: for a given g, the SISO bound's
  |(A + B·g)/(C + D·g)| equals the multi-loop entry computed directly (the
  foundations' closed_loop_matrices, analysis.mimoloop), on a grid and at points;
  the infinite-gain context against a large finite gain; Horowitz's identity
  against the exact entries; the toolbox's loop-1 bound of s12
  (|p12|(1 + |W22|)/|p22 + det P·g1|, multiloop-problems.md);
- the state space of the equivalent plant against its frequency response;
- small syntheses: a 2×2 plant and a cascade, each certified by the multi-loop
  check on the closed loop itself (verify_multiloop), not on the equivalent plants.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from ml_util import FAST, small_spec

import qftsynth as qs
from qftsynth.analysis.mimoloop import closed_loop_matrices
from qftsynth.analysis.multiloop import verify_multiloop
from qftsynth.lti.tf import ZPK
from qftsynth.model.general import general_magnitude
from qftsynth.synthesis.mlequivalent import (
    EquivalentPlant,
    LoopContext,
    inverse_terms,
    loop_terms,
)
from qftsynth.synthesis.multiloop import choose_order, stage_problem
from qftsynth.synthesis.options import SynthOptions

EXAMPLES = Path(__file__).resolve().parents[1] / "examples"
G1 = ZPK(2000.0, np.array([-1.0, -3.0]), np.array([0.0, -40.0, -300.0]))
G2 = ZPK(800.0, np.array([-2.0]), np.array([0.0, -150.0]))


@pytest.fixture(scope="module")
def ex15():
    return qs.load_spec(EXAMPLES / "qftex15.toml")


def _brute(p: np.ndarray, g1: np.ndarray, g2: np.ndarray) -> dict[str, np.ndarray]:
    """S, T, S·P, G·S of the 2×2 loop by one numpy solve per plant and frequency."""
    out = {k: np.empty(p.shape, complex) for k in ("S", "T", "SP", "GS")}
    for idx in np.ndindex(*p.shape[:2]):
        g = np.diag([g1[idx[1]], g2[idx[1]]])
        s = np.linalg.solve(np.eye(2) + p[idx] @ g, np.eye(2))
        out["S"][idx], out["T"][idx] = s, np.eye(2) - s
        out["SP"][idx], out["GS"][idx] = s @ p[idx], g @ s
    return out


def test_equivalent_plant_against_brute_force(ex15):
    values = np.array([[6.0], [6.7], [8.0]])
    omega = np.array([0.05, 1.0, 3.3, 40.0])
    p = ex15.plant.response(values, omega)
    g1, g2 = G1.freqresp(omega), G2.freqresp(omega)
    plant = EquivalentPlant(ex15.plant, 1, {0: G1})
    q = plant.response(values, omega).value
    p11, p12, p21, p22 = (p[..., i, j] for i, j in ((0, 0), (0, 1), (1, 0), (1, 1)))
    np.testing.assert_allclose(q, p22 - p12 * p21 * g1 / (1 + p11 * g1), rtol=1e-12)
    brute = _brute(p, g1, g2)
    # loop 2's SISO closed loop on p22e is the multi-loop s22, t22, (SP)22, (GS)22
    np.testing.assert_allclose(1 / (1 + q * g2), brute["S"][..., 1, 1], rtol=1e-10)
    np.testing.assert_allclose(q * g2 / (1 + q * g2), brute["T"][..., 1, 1], rtol=1e-10)
    np.testing.assert_allclose(q / (1 + q * g2), brute["SP"][..., 1, 1], rtol=1e-10)
    np.testing.assert_allclose(g2 / (1 + q * g2), brute["GS"][..., 1, 1], rtol=1e-10)
    # loop 1 open loop 2: p11; the state space has the response of the family
    np.testing.assert_allclose(EquivalentPlant(ex15.plant, 0, {}).response(values, omega)
                               .value, p11, rtol=1e-12)
    a, b, c, d = plant.state_space(values)
    for k, w in enumerate(omega):
        h = (c @ np.linalg.solve(1j * w * np.eye(a.shape[1]) - a, b) + d)[:, 0, 0]
        np.testing.assert_allclose(h, q[:, k], rtol=1e-8)


def test_open_context_shortcut_equals_the_products_with_the_identity():
    """With no loop closed by a controller, S_F = I: the terms skip the products with
    I (base_matrices' _open_matrices, LoopTerms' open_loops), and must give exactly
    what those products give for finite plants: every entry of every matrix, 2 to 4
    loops, every set of other loops at infinite gain."""
    import itertools

    from qftsynth.lti.smallmat import inv_small, matmul_small
    from qftsynth.synthesis.mlequivalent import MATRICES, LoopTerms

    rng = np.random.default_rng(3)
    for n in (2, 3, 4):
        p = rng.standard_normal((3, 5, n, n)) + 1j * rng.standard_normal((3, 5, n, n))
        g = {loop: rng.standard_normal((3, 5)) + 1j for loop in range(n)}
        eye = np.broadcast_to(np.eye(n, dtype=complex), p.shape).copy()
        for k in range(n):
            others = [x for x in range(n) if x != k]
            for m in range(len(others) + 1):
                for jj in map(list, itertools.combinations(others, m)):
                    so, r = eye, 0.0 * eye  # the general form, I written out
                    if jj:
                        sfp = matmul_small(eye, p)
                        winv = inv_small(sfp[..., jj, :][..., :, jj],
                                         nan_where_singular=False)
                        so = eye - matmul_small(matmul_small(sfp[..., :, jj], winv),
                                                eye[..., jj, :])
                        r = 0.0 * so
                        r[..., jj, :] = matmul_small(winv, eye[..., jj, :])
                    general = LoopTerms(p, so, r, k)
                    fast = loop_terms(p, g, LoopContext(k, (), tuple(jj)))
                    for mat in MATRICES:
                        for i in range(n):
                            for j in range(n):
                                for x, y in zip(fast.entry(mat, i, j),
                                                general.entry(mat, i, j), strict=True):
                                    assert np.array_equal(x, y), (n, k, jj, mat, i, j)


def test_every_entry_and_matrix_in_the_general_form(ex15):
    values = np.array([[6.0], [7.3], [8.0]])
    omega = np.array([0.02, 0.7, 6.0, 90.0])
    p = ex15.plant.response(values, omega)
    g = {0: G1.freqresp(omega)[None, :], 1: G2.freqresp(omega)[None, :]}
    brute = _brute(p, g[0][0], g[1][0])
    for k in (0, 1):
        terms = loop_terms(p, g, LoopContext(k, (1 - k,)))
        for m in ("S", "T", "SP", "GS"):
            for i in range(2):
                for j in range(2):
                    a, b = terms.entry(m, i, j)
                    x = (a + b * g[k]) / (1 + terms.q * g[k])
                    np.testing.assert_allclose(x, brute[m][..., i, j], rtol=1e-9,
                                               atol=1e-14)
    # a loop at infinite gain: the limit of a large finite one
    big = _brute(p, g[0][0], 1e13 * np.ones(omega.size))
    terms = loop_terms(p, g, LoopContext(0, (), (1,)))
    for m in ("S", "SP", "GS"):
        for i in range(2):
            for j in range(2):
                a, b = terms.entry(m, i, j)
                x = (a + b * g[0]) / (1 + terms.q * g[0])
                np.testing.assert_allclose(x, big[m][..., i, j], rtol=1e-6, atol=1e-9)
    # Horowitz's identity: s_1j = q_inf (pi_1j − pi_12 s_2j)/(1 + q_inf g1), any g2
    q_inf, pi = inverse_terms(p, g, 0, ())
    s = brute["S"]
    for j in range(2):
        x = q_inf * (pi[j] - pi[1] * s[..., 1, j]) / (1 + q_inf * g[0])
        np.testing.assert_allclose(x, s[..., 0, j], rtol=1e-9)


def test_last_loop_specs_equal_the_multiloop_entries(ex15):
    """The SISO problem of loop 2 (loop 1 designed): each spec's |(A + B·g)/(C + D·g)|
    (or native closed loop) is the multi-loop entry, on a grid and at points."""
    siso, stage = stage_problem(ex15, 1, {0: G1}, ())
    assert len(siso.specs) == 6 and len(stage.lines) == 6
    values = np.array([[6.0], [7.1], [8.0]])
    omega = np.array([0.01, 0.5, 5.0, 12.0])
    gn, gd = G2.num_den_at(1j * omega)
    resp = siso.plant.response(values, omega)
    f = np.ones((2, omega.size))
    mats = closed_loop_matrices(ex15, ex15.plant.response(values, omega),
                                np.stack([G1.freqresp(omega), G2.freqresp(omega)]), f)
    s = mats["S"]
    by_name = {sp.name: sp for sp in siso.specs}
    for name, (i, j) in (("margin s22", (1, 1)), ("sensitivity s22", (1, 1)),
                         ("margin s11", (0, 0)), ("sensitivity s11", (0, 0)),
                         ("interaction s12", (0, 1)), ("interaction s21", (1, 0))):
        sp = by_name[name]
        if sp.is_general:
            mag = general_magnitude(sp.terms, siso.plant, values, omega, gn[None, :],
                                    gd[None, :], resp.num, resp.den)
            ww = np.repeat(omega, values.shape[0])
            rows = np.tile(values, (omega.size, 1))
            gpn, gpd = G2.num_den_at(1j * ww)
            pr = siso.plant.response(rows, np.unique(ww))
            col = np.searchsorted(np.unique(ww), ww)
            pn, pd = pr.num[np.arange(ww.size), col], pr.den[np.arange(ww.size), col]
            points = general_magnitude(sp.terms, siso.plant, rows, ww, gpn, gpd, pn, pd,
                                       grid=False)
            np.testing.assert_allclose(points.reshape(omega.size, -1).T, mag, rtol=1e-10)
        else:
            assert sp.kind == "output_disturbance"
            mag = np.abs(1 / (1 + resp.value * G2.freqresp(omega)[None, :]))
        np.testing.assert_allclose(mag, np.abs(s[..., i, j]), rtol=1e-9)


def test_first_loop_bounds_are_the_toolboxs(ex15):
    """Loop 1 before loop 2: its row's entries by Horowitz's identity where loop 2's
    row has specs (ω ≤ 10), bracketed with g2 = 0 and g2 = ∞ elsewhere; the s12
    bound is the toolbox's |p12|(1 + |W22|)/|p22 + det P·g1| (multiloop-problems.md)."""
    siso, stage = stage_problem(ex15, 0, {}, (1,))
    names = [sp.name for sp in siso.specs]
    assert names == ["margin s11 (identity) [0, 10]", "margin s11 (open) [10, ∞]",
                     "margin s11 (at inf) [10, ∞]", "sensitivity s11 (identity)",
                     "interaction s12 (identity)"]
    assert any("left to loop 2" in x for x in stage.lines)
    values = np.array([[6.0], [8.0]])
    omega = np.array([0.1, 2.0, 9.0])
    gn, gd = G1.num_den_at(1j * omega)
    resp = siso.plant.response(values, omega)
    sp = siso.specs[names.index("interaction s12 (identity)")]
    mag = general_magnitude(sp.terms, siso.plant, values, omega, gn[None, :], gd[None, :],
                            resp.num, resp.den)
    p = ex15.plant.response(values, omega)
    det = p[..., 0, 0] * p[..., 1, 1] - p[..., 0, 1] * p[..., 1, 0]
    w22 = np.minimum(1.8, 0.01 * omega)  # margin 1.8 and sensitivity 0.01 ω below 10
    toolbox = np.abs(p[..., 0, 1]) * (1 + w22) / np.abs(p[..., 1, 1] + det * G1.freqresp(omega))
    np.testing.assert_allclose(mag, toolbox, rtol=1e-10)
    # the bracket with g2 = ∞: |1/(1 + g1 det P/p22)|
    sp = siso.specs[names.index("margin s11 (at inf) [10, ∞]")]
    mag = general_magnitude(sp.terms, siso.plant, values, omega, gn[None, :], gd[None, :],
                            resp.num, resp.den)
    np.testing.assert_allclose(mag, np.abs(1 / (1 + det / p[..., 1, 1] * G1.freqresp(omega))),
                               rtol=1e-10)


def test_the_order(ex15, tmp_path):
    order, reason = choose_order(ex15)
    assert order == (0, 1) and "given" in reason
    text = (EXAMPLES / "qftex15.toml").read_text().replace("order = [1, 2]", "")
    (tmp_path / "x.toml").write_text(text)
    order, reason = choose_order(qs.load_spec(tmp_path / "x.toml"))
    assert order == (0, 1) and "fastest" in reason and "λ11" in reason


_SMALL = small_spec("small2x2", '[[["a"], ["0.1"]], [["0.2"], ["2"]]]')

# (no time limit: the result then does not depend on how busy the machine is)


@pytest.fixture(scope="module")
def small(tmp_path_factory):
    path = tmp_path_factory.mktemp("small") / "s.toml"
    path.write_text(_SMALL)
    problem = qs.load_spec(path)
    return path, problem, qs.run_synthesis(problem, options=FAST)


def test_small_2x2_synthesis_certified_on_the_multiloop_loop(small):
    _, problem, result = small
    assert [lp.loop for lp in result.loops] == list(result.loop_order)
    assert len(result.design.controllers) == 2
    assert result.certified, result.diagnosis
    again = verify_multiloop(problem, result.design, time_domain=False)
    assert again.certified and again.stability.stable
    khf = result.design.khf_db
    assert sum(khf) == pytest.approx(result.design.extra["khf_db_sum"])
    d = result.design.to_dict(result.report)
    assert d["loop_order"] == [i + 1 for i in result.loop_order]
    assert len(d["high_frequency_gain"]) == 2 and "controller" not in d


# the toolbox's examples 7 and 8 with fewer plants and a static inner controller (its
# plant p_inner = k is static too: the published G2 = 5/((s/500 + 1)(s/22000 + 1)))
_CASCADE = (EXAMPLES / "toolbox_cascade.toml").read_text().replace(
    "points = 5", "points = 3").replace(
    "[cascade]", "[verification]\npoints = 3\nrandom = 20\n\n[cascade]").replace(
    "[[controller]]                 # g2, the inner controller\nreal_poles = 2",
    "[[controller]]                 # g2, the inner controller")


def test_cascade_inner_first_certified(tmp_path):
    (tmp_path / "c.toml").write_text(_CASCADE)
    problem = qs.load_spec(tmp_path / "c.toml")
    result = qs.run_synthesis(problem, options=FAST)
    assert result.method == "inner first"
    assert [lp.label for lp in result.loops] == ["inner", "outer"]
    assert result.certified, result.diagnosis
    assert verify_multiloop(problem, result.design, time_domain=False).certified


def test_synth_command_writes_the_multiloop_design(small, tmp_path, monkeypatch, capsys):
    """``qftsynth synth`` of a multi-loop spec: per-loop lines, the table, design.json
    of CONTRACT §8 (controllers, prefilters, loop_order, a list of khf), report.md
    with the loop order's reason and each loop's khf (the synthesis itself is the
    fixture's, so that the test stays fast)."""
    import json

    import qftsynth.synthesis.run as run
    from qftsynth.cli import main

    path, _, result = small
    monkeypatch.setattr(run, "run_synthesis", lambda problem, options, progress: result)
    code = main(["synth", str(path), "--out", str(tmp_path / "out")])
    out = capsys.readouterr().out
    assert code == 0 and "CERTIFIED" in out
    assert "loop 1: g(s) =" in out and "khf per loop" in out and "loop order" in out
    data = json.loads((tmp_path / "out" / "design.json").read_text())
    assert len(data["controllers"]) == 2 and data["prefilters"] is None
    assert data["loop_order"] == [i + 1 for i in result.loop_order]
    assert data["high_frequency_gain"] == pytest.approx(list(result.design.high_frequency_gains))
    assert "controller" not in data and data["certified"] is True
    report = (tmp_path / "out" / "report.md").read_text()
    assert "## Synthesis" in report and result.order_reason in report
    for khf in result.design.khf_db:
        assert f"{khf:.2f}" in report
    back = qs.load_design(tmp_path / "out" / "design.json")
    assert [g.gain for g in back.controllers] == pytest.approx(
        [g.gain for g in result.design.controllers])


def test_an_overrun_time_limit_is_said():
    """A run longer than its time limit says so (notes, design.json), since its result
    then depends on the machine's load; within the limit, or without one, nothing."""
    import time

    from qftsynth.synthesis.multiloop import overrun

    notes, extra = overrun(SynthOptions(time_limit=1.0), time.perf_counter() - 5.0)
    assert notes and "time limit of 1 s" in notes[0]
    assert extra["time_limit_reached"] and extra["time_limit_exceeded_s"] >= 5.0
    assert overrun(SynthOptions(time_limit=60.0), time.perf_counter()) == ([], {})
    assert overrun(SynthOptions(time_limit=None), time.perf_counter() - 1e4) == ([], {})

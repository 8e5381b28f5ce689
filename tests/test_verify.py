"""Dense verification against independent references.

References:
- toolbox_1/manual figures from the issue's independent reference run (dense
  grid): stability worst about -0.34 dB near 66 rad/s, output disturbance about
  -0.01 dB at the lowest frequency, input disturbance about -11.6 dB.
- python-control's own frequency response and feedback poles, plant by plant,
  as the brute-force oracle of the vectorized paths.
"""

from __future__ import annotations

import control
import numpy as np
import pytest

import qftsynth as qs
from qftsynth.analysis.certificate import TrackingSpread
from qftsynth.analysis.check import verification_samples
from qftsynth.lti.poly import batched_roots
from qftsynth.lti.steps import step_batch
from qftsynth.model.plant import sample_parameters

EXAMPLES = __import__("pathlib").Path(__file__).resolve().parents[1] / "examples"


def _hand(problem, name):
    h = problem.hand_design(name)
    return qs.Design(h.controller, h.prefilter, problem=problem.name, name=name)


@pytest.fixture(scope="module")
def toolbox1():
    p = qs.load_spec(EXAMPLES / "toolbox_1.toml")
    return p, qs.verify(p, _hand(p, "manual"), time_domain=False)


def test_toolbox1_manual_matches_reference(toolbox1):
    _, r = toolbox1
    assert r.certified
    st = r.check("stability")
    assert st.worst_excess_db == pytest.approx(-0.34, abs=0.05)
    assert 60 < st.at_frequency < 72
    od = r.check("output_disturbance")
    assert od.worst_excess_db == pytest.approx(-0.01, abs=0.05)
    assert od.at_frequency == pytest.approx(r.omega.min())
    assert r.check("input_disturbance").worst_excess_db == pytest.approx(-11.6, abs=0.05)
    assert r.n_unstable == 0


def test_default_verification_set_is_dense(toolbox1):
    p, r = toolbox1
    values, nominal, _ = verification_samples(p)
    assert values.shape[0] >= 4000
    assert r.n_plants == values.shape[0]
    assert np.allclose(values[nominal], p.plant.nominal_values())
    # every vertex of the box is in the set
    k = values[:, :3]
    for corner in [(1, 1, 20), (10, 5, 30), (1, 5, 30), (10, 1, 20)]:
        assert np.any(np.all(np.isclose(k, corner), axis=1))
    assert r.omega.size >= 2000
    assert r.omega.min() <= p.design_omega.min() / 10 * 1.0001
    assert r.omega.max() >= p.design_omega.max() * 10 / 1.0001


def test_vectorized_excess_equals_plant_by_plant_control_oracle():
    p = qs.load_spec(EXAMPLES / "toolbox_1.toml")
    d = _hand(p, "manual")
    rng = np.random.default_rng(3)
    values = sample_parameters(p.plant.parameters, "random", 12, 5)
    w = np.logspace(-2, 3, 150)
    r = qs.verify(p, d, omega=w, values=values, time_domain=False)
    g = d.controller
    worst = {"stability": -np.inf, "input_disturbance": -np.inf}
    for row in r.parameters:
        k, a, b = row
        plant = control.tf([k], [1, a + b, a * b])
        loop = plant * g
        t = control.feedback(loop, 1)
        ps = control.feedback(plant, g)
        tj = np.abs(t(1j * w))
        psj = np.abs(ps(1j * w))
        worst["stability"] = max(worst["stability"], np.max(20 * np.log10(tj / 1.2)))
        band = w <= 50
        worst["input_disturbance"] = max(worst["input_disturbance"],
                                         np.max(20 * np.log10(psj[band] / 0.01)))
    assert rng is not None
    for name, ref in worst.items():
        assert r.check(name).worst_excess_db == pytest.approx(ref, abs=1e-6)


def test_closed_loop_poles_match_python_control():
    p = qs.load_spec(EXAMPLES / "toolbox_2.toml")
    d = _hand(p, "manual")
    values = sample_parameters(p.plant.parameters, "vertices")
    r = qs.verify(p, d, values=values, time_domain=False, omega=np.logspace(-1, 2, 50))
    for row, max_re in zip(r.parameters, r.max_pole_real, strict=True):
        k, a = row
        cl = control.feedback(control.tf([k * a], [1, a, 0]) * d.controller, 1)
        assert max_re == pytest.approx(np.max(cl.poles().real), rel=1e-6)


def test_fip_paper_design_destabilizes_the_family():
    """DESIGN.md: the printed G stabilizes neither the printed plant nor the physical model."""
    p = qs.load_spec(EXAMPLES / "fip_paper.toml")
    r = qs.verify(p, _hand(p, "paper_qft"), time_domain=False)
    assert not r.certified
    assert r.n_unstable == r.n_plants
    printed = qs.load_spec(EXAMPLES / "fip_printed.toml")
    rp = qs.verify(printed, _hand(printed, "paper_qft"), time_domain=False)
    assert rp.n_unstable == 1
    # closed-loop poles near 1.03e4 ± 2.04e4j (DESIGN.md, re-derived there by hand)
    assert rp.max_pole_real[0] == pytest.approx(1.03e4, rel=0.02)


def test_s_zero_cancellation_pid_on_printed_plant():
    """PID on the printed plant: closed-loop poles -15647, -177.5, -90.4 (DESIGN.md);
    L = P G has the factor s in numerator (P) and denominator (PID): cancelled."""
    p = qs.load_spec(EXAMPLES / "fip_printed.toml")
    r = qs.verify(p, _hand(p, "paper_pid"))
    assert r.n_unstable == 0
    assert r.max_pole_real[0] == pytest.approx(-90.4, abs=0.2)
    assert r.step.nominal_overshoot_pct == pytest.approx(0.24, abs=0.02)
    assert not r.step.u_bounded  # improper PID: impulse in u
    assert any("improper" in n for n in r.notes)


def test_tracking_without_prefilter_uses_unit_prefilter_and_reports_spread():
    p = qs.load_spec(EXAMPLES / "toolbox_2.toml")
    h = p.hand_design("manual")
    r = qs.verify(p, qs.Design(h.controller, None, name="G only"), time_domain=False)
    assert any("F = 1" in n for n in r.notes)
    assert isinstance(r.spread, TrackingSpread)
    assert r.spread.worst_db <= 1e-3  # the manual's G leaves room for a prefilter
    # F = 1 violates the upper tracking bound somewhere (the manual needs its F)
    assert r.check("tracking").worst_excess_db > 0.5


def test_spread_extreme_plants_are_the_rows_of_t_max_and_t_min():
    # brute force: |T| of every plant at every frequency, one plant at a time through
    # python-control, and its argmax/argmin over the plants
    p = qs.load_spec(EXAMPLES / "toolbox_2.toml")
    h = p.hand_design("manual")
    values = verification_samples(p)[0][::40]
    w = np.logspace(-1, 3, 25)
    d = qs.Design(h.controller, None, name="G only")
    r = qs.verify(p, d, omega=w, values=values, time_domain=False)
    g = d.controller
    mags = []
    for row in r.parameters:
        num, den = p.plant.polynomials(row[None, :])
        loop = control.tf(num[0], den[0]) * g
        mags.append(np.abs(control.feedback(loop, 1).frequency_response(w).complex.ravel()))
    mags = np.array(mags)
    rows = r.spread.t_rows
    assert np.allclose(mags[rows[0], np.arange(w.size)], mags.max(axis=0), rtol=1e-9)
    assert np.allclose(mags[rows[1], np.arange(w.size)], mags.min(axis=0), rtol=1e-9)
    assert np.allclose(r.spread.t_max, mags.max(axis=0), rtol=1e-9)


def test_tracking_spread_checks_its_shapes():
    n = np.zeros(4)
    TrackingSpread(n, n, 0.0, 1.0, n, n, np.zeros((2, 4), int))
    with pytest.raises(ValueError, match="t_rows"):
        TrackingSpread(n, n, 0.0, 1.0, n, n, np.zeros((4,), int))
    with pytest.raises(ValueError, match="shape"):
        TrackingSpread(n, n[:3], 0.0, 1.0, n, n, np.zeros((2, 4), int))


def test_certified_requires_family_stability():
    """A loop that meets the magnitude specs but has an unstable closed loop is not certified."""
    plant = qs.ExpressionPlant(["1"], ["1", "-1"], [])  # 1/(s-1)
    prob = qs.Problem(name="unstable", plant=plant, specs=[qs.Spec.stability(1e6)],
                      design_omega=[1.0])
    # G = 0.5: L = 0.5/(s-1), closed-loop pole at +0.5 although |T| is finite everywhere
    r = qs.verify(prob, qs.Design(qs.ZPK(0.5)), time_domain=False)
    assert r.checks[0].passed
    assert r.n_unstable == 1
    assert not r.certified
    r2 = qs.verify(prob, qs.Design(qs.ZPK(5.0)), time_domain=False)
    assert r2.n_unstable == 0 and r2.certified


def test_band_from_zero_is_checked_below_the_grid_down_to_dc():
    """A prefilter dipole F = (s + 0.0098)/(s + 0.01) near s = 0 passes every grid
    point (the grid starts at 0.1 rad/s) but F(0)·T(0) = 0.98 breaks the lower
    bound 0.99 at DC. Reference by hand: 20·log10(0.99/0.98) = 0.0882 dB."""
    plant = qs.ExpressionPlant(["1"], ["1", "1"], [])  # 1/(s+1)
    spec = qs.Spec.tracking(1.05, 0.99, band=(0.0, 1.0))
    prob = qs.Problem(name="dipole", plant=plant, specs=[spec], design_omega=[1.0, 10.0])
    g = qs.ZPK(100.0, [], [0.0])  # T(0) = 1
    f = qs.ZPK(1.0, [-0.0098], [-0.01])
    on_grid = qs.verify(prob, qs.Design(g, f), omega=prob.check_omega, time_domain=False)
    assert on_grid.certified  # the hole: the grid alone misses it
    r = qs.verify(prob, qs.Design(g, f), time_domain=False)
    assert not r.certified
    assert r.checks[0].worst_excess_db == pytest.approx(20 * np.log10(0.99 / 0.98), abs=2e-3)
    assert r.checks[0].at_frequency < 0.0098 / 10
    assert any("below the check grid" in n for n in r.notes)
    # a band that starts inside the grid adds nothing
    prob2 = qs.Problem(name="dipole", plant=plant, specs=[qs.Spec.tracking(1.05, 0.99,
                                                                            band=(0.5, 1.0))],
                       design_omega=[1.0, 10.0])
    r2 = qs.verify(prob2, qs.Design(g, f), time_domain=False)
    assert r2.omega.min() == pytest.approx(prob2.check_omega.min())


def test_batched_roots_and_steps_against_scipy():
    import scipy.signal as sig

    rng = np.random.default_rng(1)
    polys = []
    for _ in range(20):
        roots = -rng.uniform(0.1, 50, size=4)
        polys.append(np.poly(roots))
    polys = np.array(polys)
    for r, c in zip(batched_roots(polys), polys, strict=True):
        assert np.allclose(np.sort(r.real), np.sort(np.roots(c).real), rtol=1e-8)
    num = np.array([[0, 0, 1.0, 2.0], [0, 0, 0, 30.0]])
    trimmed = [np.array([1.0, 2.0]), np.array([30.0])]
    den = np.array([[1, 3.0, 4.0, 2.0], [1, 6.0, 11.0, 6.0]])
    res = step_batch(num, den, 10.0, 1001, keep=2)
    for i in range(2):
        _, y = sig.step((trimmed[i], den[i]), T=res.t)
        assert np.allclose(res.curves[i], y, atol=1e-6)
    assert np.allclose(res.final, [1.0, 5.0])


def test_step_blocks_equal_the_plain_recursion():
    """step_batch computes 32 samples at a time from one state (C·Φ^j); the plain
    recursion one sample at a time (block=1) is the reference: every metric and
    the kept curves agree to rounding, on rows of mixed degree, a lightly damped
    pair, a settling time inside a block and an n_t that is no multiple of 32."""
    rng = np.random.default_rng(7)
    num, den = [], []
    for i in range(60):
        pair = complex(-rng.uniform(0.05, 3.0), rng.uniform(1.0, 20.0))
        d = np.real(np.poly([pair, pair.conjugate(), -rng.uniform(0.5, 40.0)]))
        n = np.real(np.poly([-rng.uniform(0.2, 10.0)])) if i % 3 else np.array([1.0])
        n = n * d[-1] / n[-1]
        if i % 4 == 0:  # a row of lower degree (one pole less)
            d = np.real(np.poly([pair, pair.conjugate()]))
            n = np.array([d[-1]])
        num.append(np.pad(n, (4 - n.size, 0)))
        den.append(np.pad(d, (4 - d.size, 0)))
    num, den = np.array(num), np.array(den)
    plain = step_batch(num, den, 12.0, 1999, keep=5, block=1)
    fast = step_batch(num, den, 12.0, 1999, keep=5)
    for name in ("final", "peak", "peak_abs", "end", "settling_time"):
        np.testing.assert_allclose(getattr(fast, name), getattr(plain, name), rtol=1e-10,
                                   atol=1e-12, err_msg=name)
    np.testing.assert_allclose(fast.curves, plain.curves, rtol=1e-10, atol=1e-12)
    assert np.isfinite(plain.settling_time).sum() > 30  # the settling test is exercised


def test_step_responses_added_later_equal_the_full_check():
    """with_step_responses on a frequency-domain-only report gives the step
    summary that verify(time_domain=True) computes for the same design."""
    import dataclasses

    from qftsynth.analysis.check import with_step_responses

    problem = qs.load_spec(EXAMPLES / "toolbox_2.toml")
    design = _hand(problem, problem.hand_designs[0].name)
    full = qs.verify(problem, design, box_search=False)
    quick = qs.verify(problem, design, time_domain=False, box_search=False)
    assert quick.step is None and full.step is not None
    later = with_step_responses(problem, design, quick)
    for f in dataclasses.fields(full.step):
        a, b = getattr(full.step, f.name), getattr(later.step, f.name)
        if isinstance(a, dict):  # worst_curves: {kind: (row, curve)}
            assert a.keys() == b.keys()
            for k in a:
                assert a[k][0] == b[k][0]
                np.testing.assert_array_equal(a[k][1], b[k][1], err_msg=f"{f.name} {k}")
            continue
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b), err_msg=f.name)
    assert later.certified == full.certified


def _assert_same(a, b, path="report"):
    """Field by field, arrays bit for bit."""
    import dataclasses

    if isinstance(a, dict):
        assert a.keys() == b.keys(), path
        for k in a:
            _assert_same(a[k], b[k], f"{path}.{k}")
    elif isinstance(a, np.ndarray):
        assert a.shape == b.shape and np.array_equal(a, b, equal_nan=True), path
    elif isinstance(a, tuple) and a and dataclasses.is_dataclass(a[0]):
        assert len(a) == len(b), path
        for k, (x, y) in enumerate(zip(a, b, strict=True)):
            _assert_same(x, y, f"{path}[{k}]")
    elif dataclasses.is_dataclass(a):
        for f in dataclasses.fields(a):
            _assert_same(getattr(a, f.name), getattr(b, f.name), f"{path}.{f.name}")
    else:
        assert a == b or (a != a and b != b), (path, a, b)


def test_a_prefilter_added_to_g_s_report_equals_the_full_check():
    """with_prefilter: G's check with F = 1 (its box search included) and then F is
    the report verify computes for G with F, field by field and bit for bit; an F
    that would move the check grid's low end is left to verify."""
    from qftsynth.analysis.check import with_prefilter

    problem = qs.load_spec(EXAMPLES / "toolbox_2.toml")
    design = _hand(problem, "manual")
    g_only = qs.Design(design.controller_zpk, None, problem=problem.name, name="manual")
    g_rep = qs.verify(problem, g_only, time_domain=False)
    assert g_rep.box is not None
    full = qs.verify(problem, design, time_domain=False, box_search=False)
    derived = with_prefilter(problem, design, g_rep)
    assert derived is not None
    _assert_same(derived, full)
    # this F fails tracking by more than 0.5 dB with F = 1 and holds with the manual's F
    assert g_rep.check("tracking").worst_excess_db > 0.5
    assert derived.check("tracking").worst_excess_db < 1e-3
    # a prefilter pole slower than every closed-loop pole and root of G and the bounds
    slow = qs.Design(design.controller_zpk, qs.ZPK(1e-4, [], [-1e-4]), name="slow")
    assert with_prefilter(problem, slow, g_rep) is None
    assert qs.verify(problem, slow, time_domain=False, box_search=False).omega.min() < \
        g_rep.omega.min()
    notch = qs.Design(design.controller_zpk, qs.ZPK(1.0 / 25.0, [5j, -5j], [-5.0, -5.0]),
                      name="notch")
    _assert_same(with_prefilter(problem, notch, g_rep),
                 qs.verify(problem, notch, time_domain=False, box_search=False))
    assert with_prefilter(problem, design, full) is None  # (full has F already)


def test_resonance_frequencies_equal_a_plain_loop_over_the_plants():
    """The lightly damped closed-loop poles above the grid, one array operation
    over every plant's poles, against the obvious loop (plant by plant, pole by
    pole) on random pole sets with stable, unstable, real and complex poles."""
    from qftsynth.analysis.check import resonance_frequencies

    def plain(poles, omega_max, zeta_max=0.7, limit=200):
        found = set()
        for row in poles:
            for p in row:
                if p.imag > 0 and p.real < 0 and -p.real / abs(p) < zeta_max:
                    found.update(w for w in (abs(p), p.imag) if w > omega_max)
        w = np.array(sorted(found))
        if w.size > limit:
            w = w[np.round(np.linspace(0, w.size - 1, limit)).astype(int)]
        return np.unique(np.concatenate([w * 0.98, w, w * 1.02])) if w.size else w

    rng = np.random.default_rng(3)
    for trial in range(60):
        poles = []
        for _ in range(int(rng.integers(0, 40))):
            k = int(rng.integers(0, 4))
            r = rng.normal(size=k) * 10 ** rng.uniform(0, 3, k) + \
                1j * np.abs(rng.normal(size=k)) * 10 ** rng.uniform(0, 3, k)
            poles.append(np.concatenate([r, r.conj(), -rng.uniform(0, 5, int(rng.integers(0, 2)))
                                         + 0j]))
        limit = 200 if trial % 2 else 5
        got = resonance_frequencies(poles, 10.0, limit=limit)
        want = plain(poles, 10.0, limit=limit)
        assert got.shape == want.shape  # (|p| in numpy and in Python differ by an ulp)
        np.testing.assert_allclose(got, want, rtol=1e-14)

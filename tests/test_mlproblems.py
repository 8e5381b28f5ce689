"""The further multi-loop benchmark problems (issue 28, part 5): Garcia-Sanz's heat
exchanger (examples/heat_exchanger_mimo.toml, heat_exchanger_extended.toml) and the
LV distillation column (examples/distillation_lv.toml, distillation_lv_loose.toml),
and the diagnosis of what a diagonal controller cannot meet
(qftsynth/synthesis/mldiagnosis.py). Fast: the syntheses are in
benchmarks/bench_multiloop.py."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest

import qftsynth as qs
from qftsynth.lti.tf import ZPK
from qftsynth.model.mimo import TransferMatrixPlant
from qftsynth.model.multiloop import LoopSpec, MultiLoopProblem
from qftsynth.model.plant import Parameter
from qftsynth.model.problem import ControllerStructure, Sampling, Spec
from qftsynth.synthesis.mldiagnosis import (
    diagonal_limit,
    diagonal_verdict,
    loop_conflicts,
    relative_gain,
)
from qftsynth.synthesis.multiloop import stage_problem

EXAMPLES = Path(__file__).resolve().parents[1] / "examples"

# the script's pre-compensator (MIMO/HX_MIMO_2x2_Method2.m of github.com/oygx210/QFT,
# "Dr. Garcia controller"): g_ij_a = (a s + b)/(s + 0.01)
GA = {(0, 0): (1.24, 0.16), (0, 1): (-1.53, -0.19), (1, 0): (-0.18, -0.10),
      (1, 1): (1.24, 0.16)}
HX_NAMES = ("k11", "t11", "k12", "t12", "k21", "t21", "k22", "t22")


def test_the_spec_files_load():
    mimo = qs.load_spec(EXAMPLES / "heat_exchanger_mimo.toml")
    ext = qs.load_spec(EXAMPLES / "heat_exchanger_extended.toml")
    lv = qs.load_spec(EXAMPLES / "distillation_lv.toml")
    loose = qs.load_spec(EXAMPLES / "distillation_lv_loose.toml")
    for p in (mimo, ext, lv, loose):
        assert isinstance(p, MultiLoopProblem) and p.n_loops == 2 and p.cascade is None
    assert [q.name for q in mimo.plant.uncertain] == list(HX_NAMES)
    assert [q.name for q in ext.plant.uncertain] == list(HX_NAMES)  # Ga's are fixed
    assert [h.name for h in ext.hand_designs] == ["garcia-sanz", "garcia-sanz-shp"]
    assert mimo.tracking_loops == (0, 1) and ext.tracking_loops == (0, 1)
    assert [q.name for q in lv.plant.uncertain] == ["d1", "d2"]
    # the script's specs: W_s = 1.01 on [0.001, 1000], |s/(s + 1)| and tracking to 10
    stab = next(sp for sp in ext.specs if sp.kind == "stability")
    assert stab.spec.bound.gain == pytest.approx(1.01) and stab.spec.band == (0.001, 1000.0)


def test_extended_plant_is_p_times_ga():
    """The hand-expanded entries of P·Ga against a numpy product of P(jω) and Ga(jω)
    at random parameter rows and frequencies."""
    mimo = qs.load_spec(EXAMPLES / "heat_exchanger_mimo.toml")
    ext = qs.load_spec(EXAMPLES / "heat_exchanger_extended.toml")
    rng = np.random.default_rng(3)
    lo = np.array([q.min for q in mimo.plant.parameters])
    hi = np.array([q.max for q in mimo.plant.parameters])
    rows = lo + (hi - lo) * rng.random((6, lo.size))
    omega = np.array([1e-3, 0.07, 0.5, 3.0, 200.0])
    p = mimo.plant.response(rows, omega)                       # (6, 5, 2, 2)
    names = [q.name for q in ext.plant.parameters]
    ext_rows = np.array([[dict(zip(HX_NAMES, r, strict=True)).get(n, 0.0) for n in names]
                         for r in rows])
    for n, q in enumerate(ext.plant.parameters):               # Ga's fixed values
        if not q.uncertain:
            ext_rows[:, n] = q.nominal
    px = ext.plant.response(ext_rows, omega)
    s = 1j * omega
    ga = np.empty((omega.size, 2, 2), complex)
    for (j, k), (a, b) in GA.items():
        ga[:, j, k] = (a * s + b) / (s + 0.01)
    # the plant's own entries against k/(t s + 1), then the product
    k11, t11 = rows[:, 0, None], rows[:, 1, None]
    np.testing.assert_allclose(p[:, :, 0, 0], k11 / (t11 * s[None, :] + 1), rtol=1e-12)
    np.testing.assert_allclose(px, p @ ga[None], rtol=1e-10)


def _lead(phi_deg: float, w: float) -> tuple[float, float]:
    """The QFT Toolbox's lead element (cntcvrt.m): zero at w·√α, pole at w/√α,
    α = (1 − sin φ)/(1 + sin φ)."""
    sin = math.sin(math.radians(phi_deg))
    alpha = (1 - sin) / (1 + sin)
    return w * math.sqrt(alpha), w / math.sqrt(alpha)


def test_published_gbeta_from_the_shaping_files():
    """garcia-sanz-shp against the element lists of HX_g11_b.shp and HX_g22_b.shp
    (read with scipy.io.loadmat from github.com/oygx210/QFT, MIMO/controllerDesigns:
    cont_r rows [gain], [integrator], [zero], [pole], [lead φ°, ω]), converted as
    cnt2zpk.m does: k·Π(s/z + 1)/(s·Π(s/p + 1)); and garcia-sanz against the script's
    0.9(s/0.24 + 1)/(s(s/40 + 1)) and 0.4(s/0.1 + 1)/(s(s/40 + 1))."""
    ext = qs.load_spec(EXAMPLES / "heat_exchanger_extended.toml")
    hands = {h.name: h for h in ext.hand_designs}
    shp = [(0.9, 0.24, 40.0, 10.0, 7.0), (0.75, 0.1, 40.0, 8.178418088893608,
                                          10.436713261917426)]
    eqs = [(0.9, 0.24, 40.0), (0.4, 0.1, 40.0)]
    w = np.logspace(-3, 3, 13)
    s = 1j * w
    for g, (k, z, p, phi, wl) in zip(hands["garcia-sanz-shp"].controllers, shp, strict=True):
        za, pa = _lead(phi, wl)
        ref = k * (s / z + 1) * (s / za + 1) / (s * (s / p + 1) * (s / pa + 1))
        np.testing.assert_allclose(g.freqresp(w), ref, rtol=1e-10)
    for g, (k, z, p) in zip(hands["garcia-sanz"].controllers, eqs, strict=True):
        np.testing.assert_allclose(g.freqresp(w), k * (s / z + 1) / (s * (s / p + 1)),
                                   rtol=1e-12)


def test_distillation_relative_gain():
    """Skogestad & Postlethwaite, Multivariable Feedback Control, section 3.7.2: the LV
    column's steady-state RGA λ11 = 35.1 and condition number γ = 141.7."""
    lv = qs.load_spec(EXAMPLES / "distillation_lv.toml")
    lam, cond = relative_gain(lv, 1e-9)
    assert lam[0, 0].real == pytest.approx(35.1, abs=0.05)
    assert lam[0, 1].real == pytest.approx(-34.1, abs=0.05)
    assert cond == pytest.approx(141.7, abs=0.05)


def _lv(specs, omega) -> MultiLoopProblem:
    """The LV column with ±20 % input gains (the 4 vertices), a PI structure per loop."""
    params = (Parameter("d1", -0.2, 0.2, 0.0), Parameter("d2", -0.2, 0.2, 0.0))
    plant = TransferMatrixPlant([[["87.8*(1 + d1)"], ["-86.4*(1 + d2)"]],
                                 [["108.2*(1 + d1)"], ["-109.6*(1 + d2)"]]], ["75", "1"],
                                params)
    pi = ControllerStructure(integrators=1, real_zeros=1)
    return MultiLoopProblem(name="lv-tiny", plant=plant, specs=tuple(specs),
                            design_omega=np.asarray(omega, float),
                            sampling=Sampling(method="vertices"), controllers=(pi, pi))


def _lv_specs():
    """|s_ii| ≤ 0.1 and every |(G·S)_ij| ≤ 0.1 at 0.01 rad/min: a small s_ii needs loop
    gain, with which G·S tends to P⁻¹ (|P⁻¹| ≈ 0.4·|75jω + 1| ≈ 0.5 there)."""
    return [LoopSpec("output_disturbance", Spec("output_disturbance", ZPK.constant(0.1),
                                                name="sensitivity"), ((0, 0), (1, 1))),
            LoopSpec("control_effort", Spec("control_effort", ZPK.constant(0.1),
                                            name="effort"),
                     ((0, 0), (0, 1), (1, 0), (1, 1)))]


def test_no_diagonal_controller_at_one_frequency():
    """diagonal_limit finds the frequency where no diag(g1, g2) meets the specs and
    names the entries; an obvious oracle agrees: of 20,000 random diagonal G(jω) (|g|
    log-uniform over 12 decades, any phase), each closed loop by numpy.linalg.inv on
    the 4 vertex plants, none meets every entry, and the least worst excess among them
    is above diagonal_limit's (which searches better)."""
    problem = _lv(_lv_specs(), [0.01])
    lim = diagonal_limit(problem, 0.01)
    assert lim.least_db > 1.0
    assert any(b.startswith("effort gs") for b in lim.binding)
    assert any(b.startswith("sensitivity s") for b in lim.binding)
    text = diagonal_verdict(problem, [lim], 2.0)
    assert text[0].startswith("no diagonal controller meets the specs at ω = 0.01")
    assert "λ11 = 35" in text[0]
    rng = np.random.default_rng(0)
    g = 10.0 ** rng.uniform(-6, 6, (20000, 2)) * np.exp(2j * np.pi * rng.random((20000, 2)))
    s = 0.01j
    worst = np.zeros(g.shape[0])
    for d1 in (-0.2, 0.2):
        for d2 in (-0.2, 0.2):
            p = np.array([[87.8 * (1 + d1), -86.4 * (1 + d2)],
                          [108.2 * (1 + d1), -109.6 * (1 + d2)]]) / (75 * s + 1)
            sens = np.linalg.inv(np.eye(2) + p[None] * g[:, None, :])
            gs = g[:, :, None] * sens
            ratio = np.maximum(np.abs(np.diagonal(sens, axis1=1, axis2=2)).max(axis=1) / 0.1,
                               np.abs(gs).max(axis=(1, 2)) / 0.1)
            worst = np.maximum(worst, ratio)
    assert worst.min() > 1.0
    assert 20 * np.log10(worst.min()) >= lim.least_db - 0.05


def test_loop_conflict_names_the_entries():
    """The last loop's stage (loop 1 closed by a PI): the diagnosis names the pair of
    entries no g2 meets together at 0.01 rad/min, or an entry alone."""
    problem = _lv(_lv_specs(), [0.01])
    g1 = ZPK(0.05, [-0.01], [0.0])
    siso, _ = stage_problem(problem, 1, {0: g1}, ())
    conflicts, readings = loop_conflicts(siso, 0.01)
    assert readings and conflicts
    c = conflicts[0]
    names = {c.first.spec} | ({c.second.spec} if c.second is not None else set())
    assert any("effort" in n or "sensitivity" in n for n in names)
    assert c.least_db > 0.0


def test_a_diagonal_controller_exists_under_loose_specs():
    """The contrast: with |s_ii| ≤ 2 and |(G·S)_ij| ≤ 10, loops open already meet every
    entry at 0.01 rad/min (s = I, G·S = 0), and diagonal_limit says so."""
    specs = [LoopSpec("output_disturbance", Spec("output_disturbance", ZPK.constant(2.0),
                                                 name="margin"), ((0, 0), (1, 1))),
             LoopSpec("control_effort", Spec("control_effort", ZPK.constant(10.0),
                                             name="effort"), ((0, 0), (1, 1)))]
    lim = diagonal_limit(_lv(specs, [0.01]), 0.01)
    assert lim.least_db < -3.0


def test_the_tight_column_is_beyond_a_diagonal_controller():
    """examples/distillation_lv.toml at two of its design frequencies: every diagonal
    G(jω) meeting the entries at 0.03 rad/min has a high loop gain, and at 0.1 a low
    one (where |P⁻¹| ≈ 0.4·|75jω + 1| ≈ 3 is above the effort bound 2, so high gain
    is barred, and moderate gain fails the interaction): the verdict names both."""
    from dataclasses import replace

    lv = replace(qs.load_spec(EXAMPLES / "distillation_lv.toml"),
                 design_omega=np.array([0.03, 0.1]))
    limits = [diagonal_limit(lv, w) for w in (0.03, 0.1)]
    need = limits[0].gain_range_db[0][0]
    allow = limits[1].gain_range_db[0][1]
    assert need > 40.0 and allow < 0.0
    text = diagonal_verdict(lv, limits, 2.0)
    assert text[0].startswith("no diagonal controller can meet these specs")
    assert "at 0.03 rad/s has |p11·g1|" in text[0] and "at 0.1 rad/s ≤" in text[0]
    assert "(below it interaction s12 fails)" in text[0]  # too little gain: interaction
    assert limits[1].limited_by[0][1]  # one step above the range at 0.1 something fails
    assert "λ11 = 35.1" in text[0]

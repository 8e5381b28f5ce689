"""The fast core of benchmarks/reproduce_paper.py: the flywheel-inverted-pendulum paper
(shared/paper) against qftsynth. Reference values: the paper's own formula and printed
numbers, evaluated here in plain Python; DESIGN.md's figures where it gives them."""

from pathlib import Path

import numpy as np
import pytest

import qftsynth
from qftsynth.lti.poly import batched_roots

EXAMPLES = Path(__file__).resolve().parents[1] / "examples"


@pytest.fixture(scope="module")
def physical():
    return qftsynth.load_spec(EXAMPLES / "fip_paper.toml")


@pytest.fixture(scope="module")
def printed():
    return qftsynth.load_spec(EXAMPLES / "fip_printed.toml")


def test_derived_coefficients_match_a_hand_computation(physical):
    # the paper's P(s) with its printed parameter values (SI units), by hand
    l1, lc1, m1, m2 = 0.040, 0.0192, 0.0224, 0.340
    b1, b2, j1, jc2 = 62e-6, 6.2e-6, 16.1e-6, 6.96e-6
    kb, kt, ra, g = 52.5e-3, 52.5e-3, 2.07, 9.81
    rho = kb * kt / ra + b2
    nu = kt / ra
    phi = 1 / (j1 + m2 * l1 ** 2)
    gamma = (m1 * lc1 + m2 * l1) * g
    zeta = 1 / jc2 + phi
    num = [nu * phi, 0.0]
    den = [1.0, b1 * phi + rho * zeta, phi * (b1 * rho / jc2 - gamma), -gamma * phi * rho / jc2]

    pn, pd = physical.plant.polynomials(physical.plant.nominal_values()[None, :])
    np.testing.assert_allclose(pn[0], num, rtol=1e-12)
    np.testing.assert_allclose(pd[0], den, rtol=1e-12)
    # DESIGN.md: 45.28 s / (s^3 + 194.7 s^2 - 224.5 s - 4.723e4); the paper prints 1570 s / ...
    np.testing.assert_allclose(pn[0, 0], 45.28, atol=0.005)
    for ours, ref, half_digit in zip(pd[0], [1, 194.7, -224.5, -4.723e4], [0, 0.05, 0.05, 5],
                                     strict=True):
        assert abs(ours - ref) <= half_digit
    poles = np.sort(batched_roots(pd)[0].real)
    np.testing.assert_allclose(poles, [-194.6, -15.63, 15.53], atol=0.01)
    assert np.sum(poles > 0) == 1  # "third-order system with one unstable pole"


def test_printed_controller_destabilizes_the_printed_plant(printed):
    hand = printed.hand_design("paper_qft")
    g = hand.controller
    # characteristic polynomial by hand: P = 1570 s / d(s), G = k n(s) / (s^2 m(s)); one s
    # cancels: s·m(s)·d(s) + 1570·k·n(s)
    d = [1, 278, -135, -1.66e5]
    n = np.poly([-164.2, -29.08, -0.01498])
    m = np.poly([-3.521, -4663])
    char = np.polyadd(np.polymul([1, 0], np.polymul(m, d)), 1570 * 8440e6 * n)
    roots = batched_roots(char[None, :])[0]
    rhp = roots[roots.real > 0]
    assert rhp.size == 2  # DESIGN.md: near 1.03e4 ± 2.04e4j
    np.testing.assert_allclose(sorted(rhp.imag), [-2.04e4, 2.04e4], rtol=5e-3)
    np.testing.assert_allclose(rhp.real, [1.03e4, 1.03e4], rtol=5e-3)

    report = qftsynth.verify(printed, qftsynth.Design(g, hand.prefilter), time_domain=False)
    assert report.n_unstable == 1 and not report.certified
    np.testing.assert_allclose(report.max_pole_real[0], rhp.real.max(), rtol=1e-6)


def test_pid_stabilizes_the_printed_plant_with_small_overshoot(printed):
    hand = printed.hand_design("paper_pid")
    report = qftsynth.verify(printed, qftsynth.Design(hand.controller))
    assert report.n_unstable == 0
    # DESIGN.md: max|T| = 1.004, step overshoot 0.24 %; closed-loop poles -15647, -177.5, -90.4
    np.testing.assert_allclose(report.envelopes["stability"]["max"].max(), 1.004, atol=5e-4)
    np.testing.assert_allclose(report.step.nominal_overshoot_pct, 0.24, atol=0.01)
    assert report.step.nominal_settling_time <= 0.040  # the paper's 40 ms target
    # P·G = 1570 s (9.96 s^2 + 2680 s + 160000) / (d(s) s): the s cancels
    char = np.polyadd([1, 278, -135, -1.66e5], 1570 * np.array([9.960, 2680, 160000]))
    roots = np.sort(batched_roots(char[None, :])[0].real)
    for ours, ref, half_digit in zip(roots, [-15647, -177.5, -90.4], [1, 0.05, 0.05],
                                     strict=True):
        assert abs(ours - ref) <= half_digit

"""Exact ZOH equivalents (qftsynth.model.sampled) against independent references.

References:
- python-control's ``sample_system(sys, T, method="zoh")`` (delay-free plants);
- a brute-force simulation for plants with a delay: the continuous state
  advanced in 400 exact sub-steps per period under the held, delayed input
  (the input's value looked up at each sub-step's midpoint), sampled at kT;
  against the z-domain difference equation (scipy.signal.lfilter).
"""

from __future__ import annotations

import control
import numpy as np
import pytest
import scipy.linalg
from scipy.signal import lfilter

from qftsynth.model.sampled import poly_rows, zoh_rows

T = 0.01
NUM = np.array([[0.0, 0.0, 2.0, 3.0], [0.0, 0.0, 0.0, 5.0], [1.0, 0.5, 2.0, 1.0],
                [0.0, 0.0, 0.0, 4.0]])
DEN = np.array([[1.0, 3.0, 2.0, 0.0],      # (2s + 3)/(s(s + 1)(s + 2))
                [1.0, 0.2, 25.0, 0.0],     # lightly damped pair and an integrator
                [1.0, 4.0, 6.0, 4.0],      # biproper
                [0.0, 1.0, 0.0, -400.0]])  # open-loop unstable, second order


def _simulate(num, den, tau, u):
    sys = control.ss(control.tf(np.trim_zeros(num, "f"), np.trim_zeros(den, "f")))
    a, b, c, d = (np.asarray(m) for m in (sys.A, sys.B, sys.C, sys.D))
    steps = 400
    h = T / steps
    nx = a.shape[0]
    e = scipy.linalg.expm(np.block([[a, b], [np.zeros((1, nx + 1))]]) * h)
    ph, gh = e[:nx, :nx], e[:nx, nx:]
    x = np.zeros((nx, 1))
    out = []

    def held(t):
        return u[int(np.floor(t / T + 1e-9))] if t >= -1e-12 else 0.0

    for i in range(u.size):
        out.append((c @ x).item() + d.item() * held(i * T - tau))
        for j in range(steps):
            x = ph @ x + gh * held(i * T + (j + 0.5) * h - tau)
    return np.array(out)


def test_delay_free_equals_python_control():
    nz, dz = zoh_rows(NUM, DEN, T)
    z = np.exp(1j * np.array([0.3, 3.0, 30.0, 250.0, np.pi / T * 0.999]) * T)
    for i in range(NUM.shape[0]):
        ref = control.sample_system(control.tf(np.trim_zeros(NUM[i], "f"),
                                               np.trim_zeros(DEN[i], "f")), T, method="zoh")
        mine = np.polyval(nz[i], z) / np.polyval(dz[i], z)
        np.testing.assert_allclose(mine, ref(z), rtol=1e-7)


@pytest.mark.parametrize("tau", [0.0037, 0.01, 0.023])
def test_fractional_and_whole_delays_equal_a_simulation(tau):
    u = np.random.default_rng(1).normal(size=60)
    for i in range(NUM.shape[0]):
        nz, dz = zoh_rows(NUM[i:i + 1], DEN[i:i + 1], T, tau)
        y = lfilter(nz[0], dz[0], u)
        ref = _simulate(NUM[i], DEN[i], tau, u)
        assert np.max(np.abs(y - ref)) <= 1e-8 * np.max(np.abs(ref)), (i, tau)


def test_rows_of_mixed_degree_and_delay_equal_each_alone():
    delays = np.array([0.0, 0.0037, 0.023, 0.01])
    nz, dz = zoh_rows(NUM, DEN, T, delays)
    z = np.exp(1j * np.linspace(0.1, np.pi / T * 0.99, 40) * T)
    for i in range(NUM.shape[0]):
        n1, d1 = zoh_rows(NUM[i:i + 1], DEN[i:i + 1], T, delays[i])
        np.testing.assert_allclose(np.polyval(nz[i], z) / np.polyval(dz[i], z),
                                   np.polyval(n1[0], z) / np.polyval(d1[0], z), rtol=1e-12)
    lead = dz[np.arange(dz.shape[0]), np.argmax(dz != 0, axis=1)]
    assert np.allclose(lead, 1.0)  # monic (rows of lower degree padded with zeros)


def test_poles_map_to_exp_pT():
    # the ZOH equivalent's poles are e^{pT} of the plant's (Franklin et al. §4.3)
    _, dz = zoh_rows(NUM[3:4], DEN[3:4], T)
    got = np.sort(np.roots(dz[0]).real)
    np.testing.assert_allclose(got, np.sort(np.exp(np.array([-20.0, 20.0]) * T)), rtol=1e-12)


def test_static_gain_and_improper_plant():
    nz, dz = zoh_rows(np.array([[3.0]]), np.array([[2.0]]), T, 0.004)
    assert np.allclose(nz, [[0.0, 1.5]]) and np.allclose(dz, [[1.0, 0.0]])  # 1.5/z
    with pytest.raises(ValueError, match="improper"):
        zoh_rows(np.array([[1.0, 0.0, 0.0]]), np.array([[0.0, 1.0, 1.0]]), T)


def test_poly_rows():
    r = np.array([[1.0, -2.0, 0.5 + 1j, 0.5 - 1j]])
    np.testing.assert_allclose(poly_rows(r)[0], np.poly(r[0]).real)


def test_sampled_plant_family_against_python_control():
    """SampledPlant of an expression family with an anti-aliasing filter and one
    period of computation delay: P_d(e^{jωT})·e^{−jωT} against python-control's
    sample_system of P·A for every sample."""
    from qftsynth.lti.tf import ZPK
    from qftsynth.model.plant import ExpressionPlant, Parameter, sample_parameters
    from qftsynth.model.sampled import SampledPlant

    fam = ExpressionPlant(["k"], ["1", "a", "0"], [Parameter("k", 1.0, 10.0),
                                                   Parameter("a", 1.0, 10.0)])
    aa = ZPK.from_coeffs([1.2e5], [1.0, 700.0, 1.2e5])  # a second-order low-pass
    plant = SampledPlant(fam, T, computation_delay=1, anti_aliasing=aa)
    values = sample_parameters(fam.parameters, "grid", 3)
    w = np.array([0.1, 1.0, 10.0, 100.0, 300.0])
    got = plant.response(values, w).value
    z = np.exp(1j * w * T)
    for i, row in enumerate(values):
        p = control.tf([row[0]], [1.0, row[1], 0.0]) * aa.to_control()
        ref = control.sample_system(p, T, method="zoh")(z) / z
        np.testing.assert_allclose(got[i], ref, rtol=1e-7)
    sys = plant.lti(values[0])
    assert sys.dt == T

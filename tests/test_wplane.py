"""The w-plane equivalence (qftsynth.model.wplane) against direct z-domain evaluation.

References: the z-domain values themselves (G(z) at z = e^{jωT} by numpy
products over the roots; P_d from qftsynth.model.sampled, itself tested against
python-control); stability by numpy.roots: |z| < 1 against Re w < 0.
"""

from __future__ import annotations

import numpy as np
import pytest

from qftsynth.lti.tf import ZPK
from qftsynth.model.plant import ExpressionPlant, Parameter, sample_parameters
from qftsynth.model.sampled import SampledPlant
from qftsynth.model.wplane import (
    WarpedWeight,
    WPlant,
    nu_of,
    nyquist_gain,
    omega_of,
    zpk_w_to_z,
    zpk_z_to_w,
)

T = 0.01
W = np.array([0.5, 5.0, 50.0, 200.0, 310.0])


def _random_z_zpk(rng, n_zeros, n_poles):
    def roots(n):
        out = []
        while len(out) < n:
            if n - len(out) >= 2 and rng.random() < 0.4:
                r = rng.uniform(0.2, 0.95) * np.exp(1j * rng.uniform(0.1, 3.0))
                out += [r, r.conjugate()]
            else:
                out.append(rng.uniform(-0.95, 0.99))
        return np.array(out, complex)

    return ZPK(rng.uniform(0.5, 5.0), roots(n_zeros), roots(n_poles))


@pytest.mark.parametrize("counts", [(1, 1), (1, 2), (2, 4), (0, 3), (3, 3)])
def test_controller_maps_both_ways_and_keeps_its_response(counts):
    rng = np.random.default_rng(sum(counts))
    z = np.exp(1j * W * T)
    nu = nu_of(W, T)
    for _ in range(5):
        g = _random_z_zpk(rng, *counts)
        r = counts[1] - counts[0]
        for fold in sorted({0, r}):
            gw = zpk_z_to_w(g, T, fold)
            np.testing.assert_allclose(gw(1j * nu) * (1 - 0.5j * T * nu) ** fold, g(z),
                                       rtol=1e-9)
            back = zpk_w_to_z(gw, T, fold)
            np.testing.assert_allclose(back(z), g(z), rtol=1e-9)
        # folded by its own relative degree, the w-controller has the z counts and
        # its high-frequency gain gives |G(-1)|
        gw = zpk_z_to_w(g, T, r)
        assert gw.zeros.size == counts[0] and gw.poles.size == counts[1]
        assert np.all(gw.zeros.real < 0) or counts[0] == 0  # |c| < 1 maps into Re w < 0
        assert nyquist_gain(g) == pytest.approx(abs(gw.gain) * (T / 2) ** r, rel=1e-9)


def test_roots_at_minus_one_and_at_two_over_T():
    g = ZPK(2.0, [-1.0, 0.3], [1.0, 0.5, -0.2])
    gw = zpk_z_to_w(g, T)  # z = -1 has no finite w-root
    assert gw.zeros.size == 2  # 0.3's root and one at w = 2/T (r = 1)
    np.testing.assert_allclose(zpk_w_to_z(gw, T)(np.exp(1j * W * T)), g(np.exp(1j * W * T)),
                               rtol=1e-9)
    assert nyquist_gain(g) == 0.0


def test_frequency_map():
    assert np.allclose(omega_of(nu_of(W, T), T), W)
    assert np.isinf(nu_of(np.pi / T, T))
    assert nu_of(1e-3, T) == pytest.approx(1e-3, rel=1e-8)  # ν ≈ ω far below π/T


@pytest.mark.parametrize("fold", [0, 1, 2])
def test_w_plant_response_stability_and_polynomials(fold):
    fam = ExpressionPlant(["k"], ["1", "a", "0"], [Parameter("k", 1.0, 10.0),
                                                   Parameter("a", 1.0, 10.0)])
    sampled = SampledPlant(fam, T, computation_delay=1)
    plant = WPlant(sampled, fold)
    values = sample_parameters(fam.parameters, "grid", 3)
    nu = nu_of(W, T)
    got = plant.response(values, nu).value
    want = sampled.response(values, W).value * (1 - 0.5j * T * nu) ** fold
    np.testing.assert_allclose(got, want, rtol=1e-12)
    nw, dw = plant.polynomials(values)
    for i in range(values.shape[0]):
        np.testing.assert_allclose(np.polyval(nw[i], 1j * nu) / np.polyval(dw[i], 1j * nu),
                                   got[i], rtol=1e-8)
    # a lead (r = 0) and a lag (r = 1) in z over a sweep of gains: the closed loop's
    # w-polynomial is Hurwitz exactly when its z-polynomial is Schur
    nz, dz = sampled.polynomials(values)
    seen = set()
    for k, shape in ((k, s) for k in np.geomspace(0.01, 2000.0, 30)
                     for s in (([0.95], [0.5]), ([], [0.5]))):
        g = ZPK(k, *shape)
        r = g.poles.size - g.zeros.size
        gw = zpk_z_to_w(g, T, r)
        wp = WPlant(sampled, r)
        nw, dw = wp.polynomials(values)
        gzn, gzd = g.num_den()
        gwn, gwd = gw.num_den()
        for i in range(values.shape[0]):
            cz = np.polyadd(np.polymul(dz[i], gzd), np.polymul(nz[i], gzn))
            cw = np.polyadd(np.polymul(dw[i], gwd), np.polymul(nw[i], gwn))
            schur = bool(np.all(np.abs(np.roots(np.trim_zeros(cz, "f"))) < 1.0))
            hurwitz = bool(np.all(np.roots(np.trim_zeros(cw, "f")).real < 0.0))
            assert schur == hurwitz, (k, i)
            seen.add(schur)
    assert seen == {True, False}  # the sweep crosses the stability limit


def test_warped_weight():
    wgt = ZPK.from_coeffs([1.0, 2.0], [1.0, 40.0])
    warped = WarpedWeight(wgt.gain, wgt.zeros, wgt.poles, period=T, power=1)
    nu = nu_of(W, T)
    np.testing.assert_allclose(np.abs(warped.freqresp(nu)),
                               np.abs(wgt.freqresp(W)) * np.abs(1 - 0.5j * T * nu), rtol=1e-12)

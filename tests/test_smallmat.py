"""Closed-form inverses and products of small matrix stacks (qftsynth.lti.smallmat)
against numpy's LAPACK inverse and matmul, matrix by matrix (the oracle)."""

from __future__ import annotations

import numpy as np
import pytest

from qftsynth.lti.smallmat import inv_small, matmul_small


@pytest.mark.parametrize("n", [1, 2, 3, 4, 5])
def test_inverse_matches_lapack_matrix_by_matrix(n):
    rng = np.random.default_rng(n)
    m = rng.normal(size=(7, 11, n, n)) + 1j * rng.normal(size=(7, 11, n, n))
    got = inv_small(m)
    for idx in np.ndindex(7, 11):
        np.testing.assert_allclose(got[idx], np.linalg.inv(m[idx]), rtol=1e-9, atol=1e-12)


@pytest.mark.parametrize("n", [2, 3])
def test_ill_conditioned_inverse_keeps_its_digits(n):
    # condition number about 1e6: the residual m·m⁻¹ − I stays near cond·eps
    rng = np.random.default_rng(0)
    u, _ = np.linalg.qr(rng.normal(size=(n, n)))
    v, _ = np.linalg.qr(rng.normal(size=(n, n)))
    m = u @ np.diag(np.logspace(0, -6, n)) @ v.T
    got = inv_small(m[None].astype(complex))[0]
    assert np.max(np.abs(m @ got - np.eye(n))) < 1e-8


@pytest.mark.parametrize("n", [1, 2, 3, 4])
def test_a_singular_matrix_gives_nan(n):
    m = np.ones((2, n, n), complex)
    m[1] = np.eye(n) * 2.0
    got = inv_small(m)
    if n > 1:
        assert np.all(np.isnan(got[0]))
    np.testing.assert_allclose(got[1], np.eye(n) / 2.0)


@pytest.mark.parametrize("n", [1, 2, 3, 4, 6])
def test_product_matches_matmul(n):
    rng = np.random.default_rng(10 + n)
    a = rng.normal(size=(5, 3, n, n)) + 1j * rng.normal(size=(5, 3, n, n))
    b = rng.normal(size=(5, 3, n, 2)) + 1j * rng.normal(size=(5, 3, n, 2))
    np.testing.assert_allclose(matmul_small(a, b), a @ b, rtol=1e-12, atol=1e-12)

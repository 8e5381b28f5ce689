"""A 3×3 plant designed loop by loop (qftsynth.synthesis.multiloop): the first loop
before two pending loops, the middle loop with one loop closed and one pending, the
last with both closed; the result checked by the package's multi-loop check and by an
independent brute force here (S = (I + P·G)⁻¹ by a numpy solve per plant and
frequency on a grid of the parameter, closed-loop stability from the eigenvalues of
python-control's MIMO feedback interconnection, no code of the package's checks).
"""

from __future__ import annotations

import control
import numpy as np
import pytest
from ml_util import FAST, small_spec

import qftsynth as qs
from qftsynth.analysis.multiloop import verify_multiloop

# p_ij = k_ij/(s + 1), the (1, 1) gain uncertain: diagonally dominant, every loop
# coupled to the two others
_K = [["a", "0.2", "0.1"], ["0.3", "2", "0.2"], ["0.1", "0.3", "4"]]
_SPEC = small_spec("small3x3", str([[[k] for k in row] for row in _K]).replace("'", '"'))

@pytest.fixture(scope="module")
def three(tmp_path_factory):
    path = tmp_path_factory.mktemp("m3") / "s.toml"
    path.write_text(_SPEC)
    problem = qs.load_spec(path)
    return problem, qs.run_synthesis(problem, options=FAST)


def _gains(a: float) -> np.ndarray:
    return np.array([[a, 0.2, 0.1], [0.3, 2.0, 0.2], [0.1, 0.3, 4.0]])


def test_3x3_certified_and_every_loop_designed_in_its_place(three):
    problem, result = three
    assert result.certified, result.diagnosis
    assert sorted(result.loop_order) == [0, 1, 2] and len(result.loops) == 3
    first, middle, last = result.loops
    # the first loop sees two pending loops, the middle one one, the last none: what
    # each entry became says so
    assert any("open and at infinite gain" in s or "identity" in s for s in first.lines)
    assert any("identity" in s or "infinite gain" in s for s in middle.lines)
    assert all("exact" in s for s in last.lines)
    assert verify_multiloop(problem, result.design, time_domain=False).certified


def test_3x3_result_meets_the_specs_by_brute_force(three):
    _, result = three
    g = result.design.controllers
    omega = np.logspace(-3, 3, 600)
    s = 1j * omega
    worst_diag, worst_off = 0.0, -np.inf
    for a in np.linspace(1.0, 2.0, 11):
        p = _gains(a)[None, :, :] / (s + 1.0)[:, None, None]
        gd = np.stack([gi(s) for gi in g], axis=1)                  # (n_freq, 3)
        lhs = np.eye(3)[None] + p * gd[:, None, :]                  # I + P·diag(g)
        sens = np.linalg.solve(lhs, np.broadcast_to(np.eye(3), lhs.shape))
        worst_diag = max(worst_diag, float(np.abs(np.diagonal(sens, axis1=1, axis2=2)).max()))
        band = omega <= 1.0
        weight = np.abs(s / (s + 1.0))[band]
        off = np.abs(sens[band]) * (1 - np.eye(3))[None]
        worst_off = max(worst_off, float((off.max(axis=(1, 2)) / weight).max()))
        # closed-loop stability of the MIMO interconnection, python-control's own
        plant = control.ss(-np.eye(3), _gains(a), np.eye(3), np.zeros((3, 3)))  # K/(s + 1)
        ctrl = control.append(*[control.ss(gi.to_control()) for gi in g])
        loop = control.feedback(plant * ctrl, np.eye(3))
        assert np.all(np.real(np.linalg.eigvals(loop.A)) < 0), a
    # tolerance: the check's 0.01 dB default, the brute grid not the certificate's
    assert worst_diag <= 2.0 * 10 ** (0.02 / 20)
    assert worst_off <= 10 ** (0.02 / 20)

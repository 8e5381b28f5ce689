"""A decoupling pre-compensator (qftsynth.model.precompensator: G = Gα·diag(g),
Garcia-Sanz's method 2) against independent references: the extended plant's
response and realization against a numpy product and its own transfer matrix
C(jωI − A)⁻¹B + D; the DC-inverse Gα against its definition; a synthesis on a
strongly coupled 2×2 plant (the DC gains of Garcia-Sanz's heat exchanger, his
example 8.1, λ11 ≈ 4.4) whose G = Gα·diag(g) is checked by brute force on the
plant itself (S by a numpy solve, the closed-loop poles from python-control's
MIMO feedback interconnection); design.json round trip; refused specs.
"""

from __future__ import annotations

import json

import control
import numpy as np
import pytest
from ml_util import FAST, small_spec

import qftsynth as qs
from qftsynth.analysis.multiloop import verify_multiloop
from qftsynth.errors import SpecError
from qftsynth.lti.tf import ZPK
from qftsynth.model.design import load_design
from qftsynth.model.precompensator import (
    CompensatedPlant,
    controller_matrix,
    dc_inverse,
    matrix_response,
)

# P(0) = [[7a, 9], [3, 5]] (Garcia-Sanz's heat exchanger's DC gains), one lag
_SPEC = small_spec("coupled2x2", '[[["7*a"], ["9"]], [["3"], ["5"]]]', a_range=(0.95, 1.05),
                   interaction_gain=3.0, extra="""[loops]
order = [2, 1]
precompensator = "dc_inverse"
""")

def _k(a: float) -> np.ndarray:
    return np.array([[7.0 * a, 9.0], [3.0, 5.0]])


@pytest.fixture(scope="module")
def coupled(tmp_path_factory):
    path = tmp_path_factory.mktemp("pre") / "c.toml"
    path.write_text(_SPEC)
    problem = qs.load_spec(path)
    return path, problem, qs.run_synthesis(problem, options=FAST)


def test_dc_inverse_decouples_the_nominal_dc_gain(tmp_path):
    (tmp_path / "c.toml").write_text(_SPEC)
    problem = qs.load_spec(tmp_path / "c.toml")
    alpha = np.array([[g.gain for g in row] for row in problem.precompensator])
    # Π = P(0)⁻¹ with its columns scaled to a unit diagonal: by hand, P(0) = [[7, 9],
    # [3, 5]], det 8, Π = [[5, −9], [−3, 7]]/8, so Gα = [[1, −9/7], [−3/5, 1]]
    assert alpha == pytest.approx(np.array([[1.0, -9.0 / 7.0], [-3.0 / 5.0, 1.0]]))
    extended = _k(1.0) @ alpha
    assert extended[0, 1] == pytest.approx(0.0, abs=1e-12)
    assert extended[1, 0] == pytest.approx(0.0, abs=1e-12)
    assert "DC inverse" in problem.precompensator_note


def test_compensated_plant_response_and_realization(tmp_path):
    (tmp_path / "c.toml").write_text(_SPEC)
    problem = qs.load_spec(tmp_path / "c.toml")
    # a dynamic Gα (a lag in each entry) to exercise the series realization
    galpha = ((ZPK(1.0, [], [-2.0]), ZPK(-0.5, [-1.0], [-3.0])),
              (ZPK.constant(0.2), ZPK(3.0, [], [-4.0])))
    plant = CompensatedPlant(problem.plant, galpha)
    values = np.array([[0.95], [1.05]])
    omega = np.array([0.1, 1.0, 7.0])
    got = plant.response(values, omega)
    for r, a in enumerate(values[:, 0]):
        for f, w in enumerate(omega):
            p = _k(a) / (1j * w + 1.0)
            ga = np.array([[galpha[i][j](1j * w) for j in range(2)] for i in range(2)])
            assert got[r, f] == pytest.approx(p @ ga, rel=1e-12)
    for rows, sys in plant.realization(values, 4):
        for k, r in enumerate(rows):
            for f, w in enumerate(omega):
                tf = sys.c[k] @ np.linalg.solve(1j * w * np.eye(sys.a.shape[1]) - sys.a[k],
                                                sys.b[k]) + sys.d[k]
                assert tf == pytest.approx(got[r, f], rel=1e-9, abs=1e-12)
    assert matrix_response(galpha, omega).shape == (3, 2, 2)


def test_synthesis_with_a_precompensator_meets_the_specs_on_the_plant(coupled):
    _, problem, result = coupled
    assert result.certified, result.diagnosis
    design = result.design
    assert design.precompensator is not None
    assert any("pre-compensator" in n for n in result.notes)
    g = design.controllers
    alpha = np.array([[x.gain for x in row] for row in design.precompensator])
    omega = np.logspace(-3, 3, 500)
    s = 1j * omega
    for a in np.linspace(0.95, 1.05, 9):
        p = _k(a)[None] / (s + 1.0)[:, None, None]
        gfull = alpha[None] * np.stack([gi(s) for gi in g], axis=1)[:, None, :]
        lhs = np.eye(2)[None] + p @ gfull
        sens = np.linalg.solve(lhs, np.broadcast_to(np.eye(2), lhs.shape))
        assert np.abs(np.diagonal(sens, axis1=1, axis2=2)).max() <= 2.0 * 10 ** (0.02 / 20)
        band = omega <= 1.0
        off = np.abs(sens[band][:, [0, 1], [1, 0]]) / np.abs(3 * s / (s + 1))[band][:, None]
        assert off.max() <= 10 ** (0.02 / 20)
        plant = control.ss(-np.eye(2), _k(a), np.eye(2), np.zeros((2, 2)))
        ctrl = control.append(*[control.ss(gi.to_control()) for gi in g])
        loop = control.feedback(plant * (control.ss([], [], [], alpha) * ctrl), np.eye(2))
        assert np.all(np.real(np.linalg.eigvals(loop.A)) < 0), a


def test_precompensator_design_json_round_trip(coupled, tmp_path):
    path, problem, result = coupled
    result.design.save(tmp_path / "design.json", result.report)
    data = json.loads((tmp_path / "design.json").read_text())
    assert len(data["precompensator"]) == 2 and len(data["controller_matrix"][0]) == 2
    again = load_design(tmp_path / "design.json")
    assert again.precompensator is not None
    full = controller_matrix(again.precompensator, again.controllers)
    w = np.array([0.3])
    assert full[0][1].freqresp(w) == pytest.approx(
        again.precompensator[0][1].freqresp(w) * again.controllers[1].freqresp(w))
    assert verify_multiloop(problem, again, time_domain=False).certified
    # the same controllers without Gα are another design, which this check rejects
    from dataclasses import replace

    diagonal = replace(again, precompensator=None)
    plain = replace(problem, precompensator=None)
    assert not verify_multiloop(plain, diagonal, time_domain=False).certified


def test_precompensator_refuses_input_disturbance_and_bad_shapes(tmp_path):
    bad = _SPEC + """
[[specs]]
type = "input_disturbance"
bound = 1.0
"""
    (tmp_path / "b.toml").write_text(bad)
    with pytest.raises(SpecError, match="precompensator") as exc:
        qs.load_spec(tmp_path / "b.toml")
    assert "S·P" in str(exc.value)
    shape = _SPEC.replace('precompensator = "dc_inverse"', "precompensator = [[1, 0]]")
    (tmp_path / "s.toml").write_text(shape)
    with pytest.raises(SpecError, match="2×2"):
        qs.load_spec(tmp_path / "s.toml")
    given = _SPEC.replace('precompensator = "dc_inverse"',
                          'precompensator = [[1, {num = [-1.2], den = [0.1, 1]}], [-0.6, 1]]')
    (tmp_path / "g.toml").write_text(given)
    problem = qs.load_spec(tmp_path / "g.toml")
    assert problem.precompensator[0][1].poles == pytest.approx([-10.0])
    integrating = _SPEC.replace('den = ["1", "1"]', 'den = ["1", "0"]')
    (tmp_path / "i.toml").write_text(integrating)
    with pytest.raises(SpecError, match="finite DC gain"):
        qs.load_spec(tmp_path / "i.toml")


def test_dc_inverse_is_static(tmp_path):
    (tmp_path / "c.toml").write_text(_SPEC)
    problem = qs.load_spec(tmp_path / "c.toml")
    alpha = dc_inverse(problem.plant)
    assert all(g.poles.size == 0 and g.zeros.size == 0 for row in alpha for g in row)


def test_the_published_heat_exchanger_design_two_ways():
    """Garcia-Sanz's method-2 design of his heat exchanger (example 8.1) checked two
    independent ways: with ``[loops] precompensator`` (the package forms P·Gα) and
    on examples/heat_exchanger_extended.toml, whose plant is P·Gα expanded by hand
    into expressions; the same rows, to rounding, on the box's vertices."""
    from pathlib import Path

    from qftsynth.model.design import multiloop_hand_design

    examples = Path(__file__).resolve().parents[1] / "examples"
    pre = qs.load_spec(examples / "heat_exchanger_method2.toml")
    ext = qs.load_spec(examples / "heat_exchanger_extended.toml")
    assert pre.precompensator is not None and ext.precompensator is None
    names = [p.name for p in pre.plant.parameters]
    lo = np.array([p.min for p in pre.plant.parameters])
    hi = np.array([p.max for p in pre.plant.parameters])
    corners = np.array(np.meshgrid(*zip(lo, hi, strict=True), indexing="ij")).reshape(8, -1).T

    def rows(problem) -> np.ndarray:  # the corners in the problem's own parameter order
        out = np.tile(problem.plant.nominal_values(), (corners.shape[0], 1))
        for c, p in enumerate(problem.plant.parameters):
            if p.name in names:
                out[:, c] = corners[:, names.index(p.name)]
        return out

    omega = np.logspace(-3, 3, 300)
    for hand in ("garcia-sanz", "garcia-sanz-shp"):
        a = verify_multiloop(pre, multiloop_hand_design(pre, hand), values=rows(pre),
                             omega=omega, time_domain=False)
        b = verify_multiloop(ext, multiloop_hand_design(ext, hand), values=rows(ext),
                             omega=omega, time_domain=False)
        assert [c.spec for c in a.checks] == [c.spec for c in b.checks]
        for x, y in zip(a.checks, b.checks, strict=True):
            assert x.worst_excess_db == pytest.approx(y.worst_excess_db, abs=1e-6), x.spec
        assert a.stability.stable == b.stability.stable
        assert np.allclose(a.stability.max_pole_real, b.stability.max_pole_real,
                           rtol=1e-6, atol=1e-9)
        assert a.certified == b.certified == (hand == "garcia-sanz-shp")

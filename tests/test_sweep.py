"""The dense check's pass over the plants (qftsynth.analysis.sweep): chunks on threads
give exactly what one pass gives, and both agree with an obvious per-plant loop."""

from __future__ import annotations

from pathlib import Path

import numpy as np

import qftsynth as qs
from qftsynth.analysis import sweep as sweep_module
from qftsynth.analysis.check import verification_samples
from qftsynth.analysis.sweep import sweep_plants

ROOT = Path(__file__).resolve().parents[1]


def _toolbox_1():
    problem = qs.load_spec(ROOT / "examples" / "toolbox_1.toml")
    hand = problem.hand_designs[0]
    return problem, hand.controller


def _sweep(problem, g, n_jobs, monkeypatch=None, rows_per_chunk=None):
    values, nominal, _ = verification_samples(problem)
    omega = np.union1d(problem.check_omega, problem.design_omega)
    if monkeypatch is not None:  # small chunks: many of them, on two threads
        monkeypatch.setattr(sweep_module, "_PAIRS_PER_CHUNK", rows_per_chunk * omega.size)
    return values, omega, sweep_plants(problem, values, nominal, omega, g, None, 20, n_jobs)


def test_threads_give_what_one_pass_gives(monkeypatch):
    problem, g = _toolbox_1()
    _, _, one = _sweep(problem, g, 1, monkeypatch, 97)
    _, _, two = _sweep(problem, g, 2, monkeypatch, 97)
    for name in one.worst:
        np.testing.assert_array_equal(one.worst[name], two.worst[name])
        np.testing.assert_array_equal(one.worst_idx[name], two.worst_idx[name])
        np.testing.assert_array_equal(one.env_max[name], two.env_max[name])
        np.testing.assert_array_equal(one.env_min[name], two.env_min[name])
        np.testing.assert_array_equal(one.curves[name], two.curves[name])
    np.testing.assert_array_equal(one.t_rows, two.t_rows)
    np.testing.assert_array_equal(one.t_max, two.t_max)
    assert list(one.curve_rows) == list(two.curve_rows)


def test_sweep_agrees_with_a_loop_over_the_plants(monkeypatch):
    # the oracle: |1/(1 + P·G)| plant by plant with numpy's polyval, P from the spec's
    # own coefficients, on a thinned grid; the worst excess of the output-disturbance
    # spec and its plant must match the sweep's (threads, small chunks)
    problem, g = _toolbox_1()
    values, omega, sw = _sweep(problem, g, 2, monkeypatch, 61)
    spec = next(sp for sp in problem.specs if sp.kind == "output_disturbance")
    cols = np.arange(0, omega.size, 40)
    w = omega[cols]
    gjw = g.freqresp(w)
    bound = np.abs(spec.bound.freqresp(w))
    active = spec.active(w)
    best = np.full(w.size, -np.inf)
    best_row = np.zeros(w.size, int)
    for i, row in enumerate(values):
        resp = problem.plant.response(row[None, :], w)
        s_mag = np.abs(1.0 / (1.0 + resp.num[0] / resp.den[0] * gjw))
        exc = 20.0 * np.log10(s_mag / bound)
        better = exc > best
        best = np.where(better, exc, best)
        best_row = np.where(better, i, best_row)
    got = sw.worst[spec.name][cols]
    np.testing.assert_allclose(got[active], best[active], atol=1e-9)
    assert np.all(np.isneginf(got[~active]))
    # (the same plant, unless two plants tie to rounding)
    same = sw.worst_idx[spec.name][cols][active] == best_row[active]
    assert same.mean() > 0.95

"""The searches that must not hinge on one rounding-level path: the basin hopping
where the global stage finds no basin (a patience counted in solved hops, slot
swaps) and the polish where IPOPT stops short of the samples' limits.

References: the hop rule's own definition (LoopShapeOptions.hop_patience) checked
on the candidates a real search returns; the polish's result checked by the dense
verification and box search (qftsynth.analysis.check).
"""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest

import qftsynth as qs
import qftsynth.synthesis.loopshape as ls
import qftsynth.synthesis.polishrounds as polishrounds
from qftsynth.synthesis.budget import Budget
from qftsynth.synthesis.failures import PolishState
from qftsynth.synthesis.loopshape import LoopShapeOptions, bound_fields, shape_loop
from qftsynth.synthesis.options import SynthOptions
from qftsynth.synthesis.parametrization import Parametrization, parameters_of
from qftsynth.synthesis.prepare import prepare, roll_off
from qftsynth.synthesis.structure import stability_poly


def _first_order_problem(controller: qs.ControllerStructure) -> qs.Problem:
    """k/(s + a), k in [1, 3], a in [0.5, 1.5]: stability 1.3 and output disturbance
    0.1 up to 1 rad/s, three design frequencies, a 5-point grid."""
    plant = qs.ExpressionPlant(["k"], ["1", "a"], [qs.Parameter("k", 1.0, 3.0),
                                                    qs.Parameter("a", 0.5, 1.5)])
    return qs.Problem(name="first-order", plant=plant,
                      specs=[qs.Spec.stability(1.3),
                             qs.Spec.output_disturbance(0.1, band=(0.0, 1.0))],
                      design_omega=[0.1, 1.0, 10.0], controller=controller,
                      sampling=qs.Sampling("grid", 5))


def _round0(structure: qs.ControllerStructure):
    prob = _first_order_problem(structure)
    prep = prepare(prob, SynthOptions(frequencies_per_decade=1, n_jobs=1), {},
                    lambda s: None)
    st = prep.structures[0]
    bnd = roll_off(prep.bounds, prob, st, prep.signs)
    fields = bound_fields(bnd, phase_step_deg=1.0, dilation_deg=0.0)
    stab = [stability_poly(prob, prob.plant.nominal_values(), st)]
    return prob, prep, st, bnd, fields, stab


def test_swap_slots_pair_real_roots_with_complex_pairs_of_the_same_kind():
    # x = [log k, rz1, rz2, rp1, cz ωn, cz ζ, cp1 ωn, cp1 ζ, cp2 ωn, cp2 ζ]
    par = Parametrization(qs.ControllerStructure(real_zeros=2, real_poles=1, complex_zeros=1,
                                                 complex_poles=2), 1)
    got = [(r.tolist(), w.tolist()) for r, w in ls._swap_slots(par)]
    assert got == [([1, 2], [4]), ([3], [6, 8])]
    # a kind without both has no swap
    par = Parametrization(qs.ControllerStructure(real_zeros=1, complex_poles=1), 1)
    assert ls._swap_slots(par) == []


@pytest.mark.parametrize("patience", [0, 3])
def test_hops_go_on_while_they_find_lower_basins_up_to_the_cap(patience):
    """Without a patience exactly ``hops`` rounds are drawn (hop k's candidate is
    numbered 10,000 + k); with one, the search stops at the first round after
    ``hops`` where ``patience`` solved hops in a row found nothing lower than the
    best so far by _HOP_LOWER, or at _HOP_CAP × ``hops`` rounds."""
    prob, prep, st, bnd, fields, stab = _round0(qs.ControllerStructure(real_zeros=1,
                                                                        real_poles=1))
    hops = 3
    cands = shape_loop(st, prep.signs, fields, bnd.nominal_response, stab,
                       LoopShapeOptions(n_starts=1, seed=0, hops=hops, hop_patience=patience,
                                        n_jobs=1),
                       w_range=(0.1, 10.0), root_range=prob.root_range)
    hopped = [c for c in cands if c.start >= 10_000]
    rounds = [c.start - 10_000 for c in hopped]
    assert rounds == sorted(rounds)
    if not patience:
        assert all(r < hops for r in rounds)
        return
    assert all(r < ls._HOP_CAP * hops for r in rounds)
    # replay the rule on the candidates: the solved hops since the last lower basin
    best = min(c.log10_khf for c in cands if c.start < 10_000 and c.feasible)
    since, stops = 0, []
    for c in hopped:
        since += 1
        if c.feasible and c.log10_khf < best - ls._HOP_LOWER:
            best, since = c.log10_khf, 0
        stops.append(since >= patience and c.start - 10_000 + 1 >= hops)
    # it stopped at the first hop that met the rule (or ran to the cap)
    assert not any(stops[:-1])
    assert stops[-1] or rounds[-1] == ls._HOP_CAP * hops - 1 or len(hopped) < patience


def test_hops_without_swaps_draw_as_before_and_with_swaps_start_from_each_swap(
        monkeypatch):
    """Without swaps a hop starts from the incumbent moved by N(0, 0.3) in every root
    coordinate and N(0, 0.2) in ζ, drawn from ``default_rng(seed)`` (the rule before
    swaps, written out here); with swaps the first hop starts from the incumbent
    with its real zero's log-magnitude and its zero pair's log ωn exchanged."""
    prob, prep, st, bnd, fields, stab = _round0(qs.ControllerStructure(
        real_zeros=1, complex_zeros=1, real_poles=1, complex_poles=1))
    # x = [log k, rz, rp, cz ωn, cz ζ, cp ωn, cp ζ]
    tried: list[np.ndarray] = []
    real_gain = ls._best_gain

    def record(param, x, *args, **kwargs):
        tried.append(np.array(x))
        return real_gain(param, x, *args, **kwargs)

    monkeypatch.setattr(ls, "_best_gain", record)
    hops, seed = 4, 3

    def search(swap):
        tried.clear()
        cands = shape_loop(st, prep.signs, fields, bnd.nominal_response, stab,
                           LoopShapeOptions(n_starts=1, seed=seed, hops=hops, hop_swap=swap,
                                            n_jobs=1),
                           w_range=(0.1, 10.0), root_range=prob.root_range)
        inc = min((c for c in cands if c.start < 10_000 and c.feasible),
                  key=lambda c: c.log10_khf)
        return inc, tried[-hops]  # (the hops' gain scans are the last ones)

    par = Parametrization(st, 1)
    lbx, ubx = par.bounds(*prob.root_range, LoopShapeOptions().zeta)
    inc, first = search(0.0)
    rng = np.random.default_rng(seed)
    want = inc.x.copy()
    want[1:] += rng.normal(0.0, 0.3, size=want.size - 1)
    want[[4, 6]] = inc.x[[4, 6]] + rng.normal(0.0, 0.2, size=2)
    assert np.allclose(first, np.clip(want, lbx, ubx), rtol=0, atol=1e-12)
    inc, first = search(0.5)
    want = inc.x.copy()
    want[1], want[3] = inc.x[3], inc.x[1]
    assert np.allclose(first, np.clip(want, lbx, ubx), rtol=0, atol=1e-12)


def test_a_polish_that_stops_short_unstable_starts_again_within_a_step(monkeypatch):
    """A polish round that IPOPT stops at its iteration limit with the nominal loop
    unstable (toolbox_ex5_acc's round 0 from a start moved by 10⁻⁶ relative, 2 of
    30 moves) does not end the polish: it starts again from the round's start,
    confined to the step _LOCAL_STEP around it, and certifies (verify agrees)."""
    prob = _first_order_problem(qs.ControllerStructure(real_zeros=1, real_poles=1))
    res = qs.run_synthesis(prob, options=SynthOptions(n_starts=2, seed=1, polish=False,
                                                         n_jobs=1, time_limit=None))
    assert res.certified, res.diagnosis
    structure = res.structure
    par = Parametrization(structure, 1)
    x0 = parameters_of(par, res.design.controller_zpk)
    lbx, ubx = par.bounds(*prob.root_range, LoopShapeOptions().zeta)
    lbx, ubx = np.minimum(lbx, x0), np.maximum(ubx, x0)
    tpl = qs.templates(prob, np.logspace(-1, 1, 7))
    stab = [stability_poly(prob, prob.plant.nominal_values(), structure)]
    state = PolishState.of(tpl, stab, SynthOptions(polish_iterations=2400), Budget(None))
    calls = []
    real = polishrounds.polish_on_samples

    def polish(problem, st_, sign, x_start, templates, stab, lo, hi, **kw):
        calls.append((np.array(x_start), np.array(lo), np.array(hi)))
        got = real(problem, st_, sign, x_start, templates, stab, lo, hi, **kw)
        if len(calls) == 1:  # as if IPOPT had wandered off and stopped there
            return replace(got, status="Maximum_Iterations_Exceeded", nominal_stable=False)
        return got

    monkeypatch.setattr(polishrounds, "polish_on_samples", polish)
    said: list[str] = []
    got = polishrounds._polish_rounds(prob, structure, 1, x0, lbx, ubx, 0.0, state,
                                   SynthOptions(n_jobs=1), said.append)
    text = "\n".join(said)
    assert "again from this round's start, within a step of it" in text, text
    assert got is not None, text
    x_start, lo, hi = calls[1]
    assert np.array_equal(x_start, x0)
    assert np.allclose(lo, np.maximum(lbx, x0 - polishrounds._LOCAL_STEP))
    assert np.allclose(hi, np.minimum(ubx, x0 + polishrounds._LOCAL_STEP))
    pol, rep = got
    assert rep.certified
    assert qs.verify(prob, qs.Design(pol.zpk, None), time_domain=False).certified

"""The global stage: exact lowest gains against brute-force scans, and the screen."""

from __future__ import annotations

from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

import qftsynth as qs
from qftsynth.synthesis.globalstage import (
    GlobalOptions,
    global_stage,
    least_relaxation,
    lowest_gain,
    stable_gain_intervals,
    stable_gain_pieces,
)
from qftsynth.synthesis.parametrization import Parametrization
from qftsynth.synthesis.structure import stability_poly

ROOT = Path(__file__).resolve().parents[1]


def _stable(char: np.ndarray, shift: float = 0.0) -> bool:
    r = np.roots(np.trim_zeros(char, "f"))
    return bool(np.all(r.real < -shift))


def test_stable_gains_closed_form():
    # K/(s(s+1)(s+2)): s³ + 3s² + 2s + K is Hurwitz for 0 < K < 6 (Routh: 3·2 > K)
    out = stable_gain_intervals(np.array([1.0]), np.array([1.0, 3.0, 2.0, 0.0]))
    assert len(out) == 1
    assert out[0][0] == 0.0
    assert out[0][1] == pytest.approx(6.0, rel=1e-9)


def test_stable_gains_conditionally_stable_against_scan():
    # a conditionally stable loop: (s+1)²/(s(s−1)(s+5)(s+6)) has a band of stable
    # gains bounded on both sides; every scanned gain's roots must agree with the
    # intervals (away from the breakpoints themselves)
    num = np.poly([-1.0, -1.0])
    den = np.poly([0.0, 1.0, -5.0, -6.0])
    for shift in (0.0, 0.3):
        intervals = stable_gain_intervals(num, den, shift)
        assert intervals, "some gain stabilizes this loop"
        for k in np.logspace(-2, 4, 400):
            inside = any(a < k < b for a, b in intervals)
            near = any(abs(np.log(k / e)) < 1e-3 for ab in intervals for e in ab if 0 < e < np.inf)
            if not near:
                assert inside == _stable(den + k * np.pad(num, (den.size - num.size, 0)),
                                         shift), (shift, k)


def _loop_of(g, plant):
    """(num, den) of the nominal loop P·G, equal lengths, common s factors cancelled."""
    pn, pd, cancel = plant
    gn, gd = g.num_den()
    nl, dl = np.polymul(pn, gn), np.polymul(pd, gd)
    w = max(nl.size, dl.size)
    nl, dl = np.pad(nl, (w - nl.size, 0)), np.pad(dl, (w - dl.size, 0))
    if cancel:
        nl, dl = nl[:-cancel], dl[:-cancel]
    return nl, dl


def _brute_lowest(structure, sign, x_roots, bnd, plant, margin_db):
    """Scan log10 gain on a 0.0005 grid: the first gain allowed at every bound
    frequency (Bounds.margin_db >= margin) whose nominal closed loop is stable."""
    param = Parametrization(structure, sign)
    gains = np.arange(-6.0, 14.0, 0.0005)
    g1 = param.to_zpk(np.concatenate([[0.0], x_roots]))
    l1 = bnd.nominal_response * g1.freqresp(bnd.omega)
    ok = np.ones(gains.size, bool)
    for j in range(bnd.omega.size):
        mag = 20 * np.log10(abs(l1[j])) + 20 * gains
        ok &= bnd.margin_db(j, mag, np.rad2deg(np.angle(l1[j])), by_index=True) >= margin_db
    nl, dl = _loop_of(g1, plant)
    # the first allowed gain whose closed loop is stable: every allowed gain's
    # characteristic roots, in order, a block at a time (np.linalg.eigvals of the
    # companion matrices; the same roots np.roots finds one polynomial at a time)
    idx = np.flatnonzero(ok)
    for k in range(0, idx.size, 2048):
        block = idx[k:k + 2048]
        stable = _stable_rows(dl[None, :] + 10.0 ** gains[block, None] * nl[None, :])
        if stable.any():
            return gains[block[int(np.argmax(stable))]]
    return np.inf


def _stable_rows(chars: np.ndarray) -> np.ndarray:
    """_stable of each row (descending coefficients), rows of one degree at once."""
    lead = chars[:, 0]
    out = np.zeros(chars.shape[0], bool)
    regular = lead != 0.0
    for i in np.flatnonzero(~regular):  # a degree that drops: one at a time
        out[i] = _stable(chars[i])
    rows = chars[regular]
    n = chars.shape[1] - 1
    if rows.shape[0] and n:
        comp = np.zeros((rows.shape[0], n, n))
        comp[:, 0, :] = -rows[:, 1:] / rows[:, :1]
        comp[:, np.arange(1, n), np.arange(n - 1)] = 1.0
        out[regular] = np.all(np.linalg.eigvals(comp).real < 0.0, axis=1)
    elif rows.shape[0]:
        out[regular] = True
    return out


def test_the_block_stability_oracle_agrees_with_np_roots():
    """_stable_rows (the scan's blocks) against _stable (np.roots, one at a time) on
    random polynomials, a degree drop among them."""
    rng = np.random.default_rng(5)
    chars = rng.normal(size=(300, 6)) + np.array([3.0, 4.0, 5.0, 3.0, 1.5, 0.5])
    chars[::50, 0] = 0.0
    assert (_stable_rows(chars) == np.array([_stable(c) for c in chars])).all()


def _random_root_sets(problem, n_phase, box, n, rng_seed):
    """(bounds at the design frequencies, structure, nominal stability polynomial,
    parametrization of sign +1, n uniform random root sets in the log box)."""
    omega = problem.design_omega
    bnd = qs.bounds(problem, qs.templates(problem, omega), n_phase=n_phase)
    st = problem.controller
    plant = stability_poly(problem, problem.plant.nominal_values(), st)
    param = Parametrization(st, 1)
    lo, hi = param.bounds(*box, (0.1, 1.5))
    roots = np.random.default_rng(rng_seed).uniform(lo[1:], hi[1:], size=(n, param.n - 1))
    return bnd, st, plant, param, roots


@pytest.mark.parametrize("example", ["toolbox_1", "toolbox_2"])
def test_lowest_gain_against_scan(example):
    problem = qs.load_spec(ROOT / "examples" / f"{example}.toml")
    omega = problem.design_omega
    bnd, st, plant, _, roots = _random_root_sets(
        problem, 180, (omega.min() / 100, omega.max() * 100), 60, 3)
    fast = lowest_gain(st, 1, roots, bnd, plant, margin_db=0.0)
    assert np.isfinite(fast).sum() >= 3  # the test must see feasible sets
    for x, f in zip(roots, fast, strict=True):
        slow = _brute_lowest(st, 1, x, bnd, plant, 0.0)
        if np.isfinite(slow) or np.isfinite(f):
            # the scan's step is 0.0005 (log10), the fast path's pick 1e-4 inside a gap
            assert f == pytest.approx(slow, abs=1.2e-3), (x, f, slow)


def test_global_stage_seeds_meet_the_bounds_and_do_not_depend_on_the_seed():
    problem = qs.load_spec(ROOT / "examples" / "toolbox_1.toml")
    omega = problem.design_omega
    bnd = qs.bounds(problem, qs.templates(problem, omega), n_phase=360)
    st = problem.controller
    plant = stability_poly(problem, problem.plant.nominal_values(), st)
    best = []
    for seed in (0, 1, 2):
        res = global_stage(st, [1], bnd, plant, (omega.min() / 100, omega.max() * 100),
                           GlobalOptions(n_points=1024, seed=seed))
        assert res.seeds
        s = res.seeds[0]
        g = Parametrization(st, s.sign).to_zpk(s.x)
        l0 = bnd.nominal_response * g.freqresp(bnd.omega)
        for j in range(bnd.omega.size):
            m = bnd.margin_db(j, 20 * np.log10(abs(l0[j])), np.rad2deg(np.angle(l0[j])),
                              by_index=True)
            assert m >= 0.05 - 1e-6
        best.append(20 * s.log10_khf)
    assert max(best) - min(best) < 0.1


def test_nominal_check_rejects_peaks_between_design_frequencies():
    """toolbox example 4's fixed plant 10/(s(s+1)) with bounds at its two design
    frequencies only (10 and 100 rad/s): most root sets' lowest gains put the
    nominal |T| far over 1.2 between them. With the nominal check every finite
    cost is a gain whose nominal |T|, evaluated directly (ZPK.freqresp, numpy)
    on the check grid, holds both specs; and the check only removes sets."""
    from qftsynth.synthesis.prepare import nominal_check

    problem = qs.load_spec(ROOT / "benchmarks" / "corpus" / "toolbox_ex4_classical.toml")
    omega = problem.design_omega
    bnd, st, plant, param, roots = _random_root_sets(
        problem, 360, (omega.min() / 100, omega.max() * 100), 400, 5)
    check = nominal_check(problem)
    plain = lowest_gain(st, 1, roots, bnd, plant)
    checked = lowest_gain(st, 1, roots, bnd, plant, nominal=check)
    assert np.all(checked[np.isfinite(checked)] == plain[np.isfinite(checked)])
    assert np.isfinite(checked).sum() >= 3
    w = problem.check_omega
    p0 = 10.0 / (1j * w * (1j * w + 1.0))
    rejected = 0
    for x, c, c0 in zip(roots, checked, plain, strict=True):
        if not np.isfinite(c0):
            continue
        l0 = p0 * param.to_zpk(np.concatenate([[c0], x])).freqresp(w)
        t = np.abs(l0 / (1 + l0))
        held = np.all(t <= 1.2 * (1 + 1e-6)) and np.all(t[w >= 10] <= 0.707 * (1 + 1e-6))
        if np.isfinite(c):
            assert held
        elif not held:
            rejected += 1
    assert rejected >= 1  # the test sees sets the bounds alone let through


def test_refine_seeds_descends_from_given_root_sets_and_meets_the_bounds():
    """refine_seeds from the global stage's seeds themselves: each result costs no
    more than its start's exact lowest gain (lowest_gain, the same cost), and meets
    every bound by the margin at every design frequency (Bounds.margin_db)."""
    from qftsynth.synthesis.globalstage import refine_seeds

    problem = qs.load_spec(ROOT / "examples" / "toolbox_1.toml")
    omega = problem.design_omega
    bnd = qs.bounds(problem, qs.templates(problem, omega), n_phase=360)
    st = problem.controller
    plant = stability_poly(problem, problem.plant.nominal_values(), st)
    box = (omega.min() / 100, omega.max() * 100)
    res = global_stage(st, [1], bnd, plant, box, GlobalOptions(n_points=256, refine_evals=0))
    assert res.seeds
    starts = [(s.sign, s.x) for s in res.seeds]
    out = refine_seeds(st, starts, bnd, plant, box, GlobalOptions(refine_evals=100))
    assert out and len(out) <= len(starts)
    before = min(lowest_gain(st, 1, x[None, 1:], bnd, plant, margin_db=0.05)[0]
                 for _, x in starts)
    assert out[0].log10_khf <= before + 1e-12
    for seed in out:
        g = Parametrization(st, seed.sign).to_zpk(seed.x)
        l0 = bnd.nominal_response * g.freqresp(bnd.omega)
        m = [bnd.margin_db(j, 20 * np.log10(abs(l0[j])), np.rad2deg(np.angle(l0[j])),
                           by_index=True) for j in range(bnd.omega.size)]
        assert min(m) >= 0.05 - 1e-6


def test_stable_gain_pieces_agree_with_the_single_row_function():
    """The batched breakpoints and piece tests (stable_gain_pieces) against
    stable_gain_intervals row by row (the reference: one root test per piece,
    checked against a gain scan above), on random loops of mixed degree with
    common leading zeros, with and without a shift."""
    rng = np.random.default_rng(11)
    for shift in (0.0, 0.4):
        rows_n, rows_d = [], []
        for _ in range(120):
            zeros = rng.uniform(-8, 3, size=rng.integers(0, 4))
            poles = np.concatenate([rng.uniform(-8, 3, size=rng.integers(1, 5)),
                                    np.zeros(rng.integers(0, 2))])
            n = np.atleast_1d(np.poly(zeros)) * rng.choice([-1.0, 1.0])
            d = np.atleast_1d(np.poly(poles))
            w = 8  # common width: leading zeros in both for the low-order rows
            rows_n.append(np.pad(n, (w - n.size, 0)))
            rows_d.append(np.pad(d, (w - d.size, 0)))
        edges, stable = stable_gain_pieces(np.array(rows_n), np.array(rows_d), shift)
        for i in range(len(rows_n)):
            want = stable_gain_intervals(rows_n[i], rows_d[i], shift)
            got = []
            for a, b, ok in zip(edges[i, :-1], edges[i, 1:], stable[i], strict=True):
                if ok and a < b:
                    if got and got[-1][1] == a:
                        got[-1] = (got[-1][0], b)
                    else:
                        got.append((a, b))
            assert len(got) == len(want), (i, got, want)
            for (a, b), (c, d) in zip(got, want, strict=True):
                assert a == pytest.approx(c, rel=1e-12) and b == pytest.approx(d, rel=1e-12)


@pytest.mark.parametrize("example", ["toolbox_1", "toolbox_2"])
def test_batched_cost_of_unstable_picks_equals_the_row_by_row_path(example):
    """_costs_unstable_pick (every row at once) against _cost_slow (one row at a
    time through stable_gain_intervals) on random root sets, both signs."""
    from qftsynth.synthesis.globalstage import _Problem

    problem = qs.load_spec(ROOT / "examples" / f"{example}.toml")
    omega = problem.design_omega
    bnd = qs.bounds(problem, qs.templates(problem, omega), n_phase=180)
    st = problem.controller
    plant = stability_poly(problem, problem.plant.nominal_values(), st)
    for sign in (1, -1):
        param = Parametrization(st, sign)
        lo, hi = param.bounds(omega.min() / 100, omega.max() * 100, (0.1, 1.5))
        roots = np.random.default_rng(3).uniform(lo[1:], hi[1:], size=(150, param.n - 1))
        prob = _Problem(param, bnd, bnd.nominal_response, plant, 0.05, 0.0)
        start, end = prob.lower_costs(roots)
        nl, dl = prob._loops(roots)
        fast = prob._costs_unstable_pick(nl, dl, start, end)
        for i in range(roots.shape[0]):
            gaps = start[i] < end[i]
            slow = prob._cost_slow(nl[i], dl[i], start[i][gaps], end[i][gaps])
            assert fast[i] == slow or abs(fast[i] - slow) < 1e-12, (sign, i, fast[i], slow)
        if sign == 1:
            assert np.isfinite(fast).sum() >= 10  # the test must see stabilizing sets


def test_least_relaxation_against_a_brute_force_over_gain_and_pole():
    """toolbox_1's bounds with G = K/(s + p), p confined to [0.5, 5] rad/s: no
    such G meets them. The least relaxation the bisection over the screen finds
    is compared with the obvious search: every (p, K) on a fine grid (0.002
    decades in p, 0.04 dB in K), the depth of the loop in the forbidden set by
    Bounds.margin_db (a code path of its own) at every design frequency, the
    smallest worst depth of a nominally stable loop."""
    p = qs.load_spec(ROOT / "examples" / "toolbox_1.toml")
    st = qs.ControllerStructure(real_poles=1, root_range=(0.5, 5.0))
    p = replace(p, controller=st)
    bnd = qs.bounds(p, qs.templates(p), n_phase=360)
    plant = stability_poly(p, p.plant.nominal_values(), st)
    got = least_relaxation(st, [1, -1], bnd, plant, p.root_range,
                           GlobalOptions(n_points=4096, n_seeds=1), tol_db=0.05)
    assert got is not None
    relax, found = got
    pn, pd, _ = plant
    lk = np.linspace(2.0, 5.0, 1501)  # log10 K (the gains where the loop can be stable)
    best = np.inf
    for sign in (1, -1):
        for q in np.linspace(np.log10(0.5), np.log10(5.0), 501):
            l1 = bnd.nominal_response * sign / (1j * bnd.omega + 10 ** q)
            depth = np.zeros(lk.size)
            for j in range(bnd.omega.size):
                m = bnd.margin_db(j, 20 * np.log10(abs(l1[j])) + 20 * lk,
                                  np.full(lk.size, np.rad2deg(np.angle(l1[j]))), by_index=True)
                depth = np.maximum(depth, -m)
            den = np.polymul(pd, [1, 10 ** q])
            dens = den[None, :] + np.pad(pn, (den.size - pn.size, 0))[None, :] * \
                (sign * 10 ** lk)[:, None]
            n = den.size - 1  # companion matrices, all gains at once
            comp = np.zeros((lk.size, n, n))
            comp[:, 0, :] = -dens[:, 1:] / dens[:, :1]
            comp[:, np.arange(1, n), np.arange(n - 1)] = 1.0
            stable = np.linalg.eigvals(comp).real.max(axis=1) < 0
            best = min(best, float(np.min(np.where(stable, depth, np.inf))))
    assert best > 10.0  # (far from feasible: the relaxation is worth measuring)
    assert best - 0.02 <= relax <= best + 0.05 + 0.02, (relax, best)
    # its seed meets the bounds relaxed by that much, and a stabilizing gain
    seed = found.seeds[0]
    g = Parametrization(st, seed.sign).to_zpk(seed.x)
    l0 = bnd.nominal_response * g.freqresp(bnd.omega)
    worst = max(-float(bnd.margin_db(j, 20 * np.log10(abs(l0[j])), np.rad2deg(np.angle(l0[j])),
                                     by_index=True)) for j in range(bnd.omega.size))
    assert worst <= relax + 1e-6


def _union_depth_scan(structure, sign, x_roots, bnd, plant, points=20001):
    """The least, over stabilizing gains, of the deepest depth inside the forbidden
    region over the bound frequencies (Bounds.margin_db, which reads the union of
    the intervals): each stable interval of the single-row function scanned on
    ``points`` log-even gains. (depth [dB], log10 gain), (inf, nan) if none."""
    param = Parametrization(structure, sign)
    g1 = param.to_zpk(np.concatenate([[0.0], x_roots]))
    l1 = bnd.nominal_response * g1.freqresp(bnd.omega)
    nl, dl = _loop_of(g1, plant)
    best = (np.inf, np.nan)
    for a, b in stable_gain_intervals(nl, dl):
        la = max(-12.0, np.log10(a) if a > 0 else -12.0)
        lb = min(20.0, np.log10(b) if np.isfinite(b) else 20.0)
        if la >= lb:
            continue
        gains = np.linspace(la, lb, points)[1:-1]
        worst = np.zeros(gains.size)
        for j in range(bnd.omega.size):
            m = bnd.margin_db(j, 20 * np.log10(abs(l1[j])) + 20 * gains,
                              np.rad2deg(np.angle(l1[j])), by_index=True)
            worst = np.maximum(worst, -np.minimum(m, 0.0))
        i = int(np.argmin(worst))
        if worst[i] < best[0]:
            best = (float(worst[i]), float(gains[i]))
    return best


def test_violations_of_unstabilizable_sets_against_a_scan():
    """_Problem.violations (how near a root set with no feasible stabilizing gain
    comes to the bounds) against a scan of every stabilizing gain on an open-loop
    unstable plant whose screen finds no feasible set (the magnetic levitation
    problem): the gain it returns stabilizes the nominal loop, the depth is
    Bounds.margin_db's there, and it is no deeper than the scan's least (up to
    the scan's step); no stabilizing gain <-> inf."""
    from qftsynth.synthesis.globalstage import _Problem

    problem = qs.load_spec(ROOT / "benchmarks" / "corpus" / "purohit_maglev_unstable.toml")
    omega = problem.design_omega
    bnd, st, plant, param, roots = _random_root_sets(problem, 180, problem.root_range, 40, 11)
    prob = _Problem(param, bnd, bnd.nominal_response, plant, 0.0, 0.0)
    depth, gain = prob.violations(roots)
    assert np.isfinite(depth).sum() >= 5  # the test must see stabilizable sets
    for x, d, k in zip(roots, depth, gain, strict=True):
        scan_d, _ = _union_depth_scan(st, 1, x, bnd, plant)
        assert np.isfinite(d) == np.isfinite(scan_d), x
        if not np.isfinite(d):
            continue
        nl, dl = _loop_of(param.to_zpk(np.concatenate([[k], x])), plant)
        assert _stable(nl + dl), (x, k)
        l1 = bnd.nominal_response * param.to_zpk(np.concatenate([[0.0], x])).freqresp(omega)
        union = max(-min(bnd.margin_db(j, 20 * np.log10(abs(l1[j])) + 20 * k,
                                       np.rad2deg(np.angle(l1[j])), by_index=True), 0.0)
                    for j in range(omega.size))
        assert d == pytest.approx(union, abs=1e-6), (x, d, union)
        # the scan's step is under 0.0016 decades: its least is within 0.02 dB
        assert d <= scan_d + 0.02, (x, d, scan_d)


def test_a_screen_without_feasible_sets_hands_on_its_nearest_stabilizable_ones():
    """Where no root set of the box meets the bounds with a stabilizing gain (the
    magnetic levitation problem), the global stage returns no seeds but its
    nearest stabilizable sets, least depth first, each at a stabilizing gain, and
    none when the nearest is deeper than near_max_db; where it finds seeds (toolbox
    example 1) it returns none of those."""
    from qftsynth.synthesis.options import SynthOptions
    from qftsynth.synthesis.prepare import prepare, roll_off

    problem = qs.load_spec(ROOT / "benchmarks" / "corpus" / "purohit_maglev_unstable.toml")
    prep = prepare(problem, SynthOptions(n_jobs=1), {}, lambda s: None)
    st = problem.controller
    bnd = roll_off(prep.bounds, problem, st, prep.signs)  # synth's round-0 bounds
    plant = stability_poly(problem, problem.plant.nominal_values(), st)
    opts = GlobalOptions(n_points=1024, near_max_db=np.inf)
    got = global_stage(st, [1, -1], bnd, plant, problem.root_range, opts)
    assert not got.seeds and got.near
    assert len(got.near) <= 2 * 3 * (Parametrization(st, 1).n - 1)  # 3 per coordinate
    assert list(got.near_depth_db) == sorted(got.near_depth_db)
    assert all(d > 0 for d in got.near_depth_db)
    # none when even the nearest lies deeper than near_max_db
    far = global_stage(st, [1, -1], bnd, plant, problem.root_range,
                       replace(opts, near_max_db=0.5 * got.near_depth_db[0]))
    assert not far.seeds and not far.near
    for s in got.near:
        nl, dl = _loop_of(Parametrization(st, s.sign).to_zpk(s.x), plant)
        assert _stable(nl + dl), s
    easy = qs.load_spec(ROOT / "examples" / "toolbox_1.toml")
    bnd1 = qs.bounds(easy, qs.templates(easy, easy.design_omega), n_phase=180)
    plant1 = stability_poly(easy, easy.plant.nominal_values(), easy.controller)
    got1 = global_stage(easy.controller, [1], bnd1, plant1,
                        (easy.design_omega.min() / 100, easy.design_omega.max() * 100),
                        GlobalOptions(n_points=1024))
    assert got1.seeds and not got1.near

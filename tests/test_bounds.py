"""Tests of qftsynth.qft.bounds.

Reference values come from the brute-force oracle in tests/oracle.py (direct
closed-loop evaluation of every template point on a 0.01 dB grid of |L0|),
from closed-form single-plant cases (derivations beside each), from exact
rational evaluation of the quadratic's sign, and from a brute-force interval
union written here.
"""

from __future__ import annotations

import importlib
import math
from dataclasses import replace
from fractions import Fraction
from pathlib import Path

import numpy as np
import pytest
from hypothesis import HealthCheck, assume, given, settings
from hypothesis import strategies as st
from oracle import mask_intervals, spec_levels, sweep, sweep_template

import qftsynth as qs
from qftsynth.qft import intervals, raysearch  # monkeypatched (block size, search tolerances)
from qftsynth.qft.boundary import template_boundary
from qftsynth.qft.bounds import fine_factors, spec_bound
from qftsynth.qft.intervals import quadratic_forbidden, union_intervals

# the package re-exports the function bounds(), which shadows the module attribute
bmod = importlib.import_module("qftsynth.qft.bounds")
EXAMPLES = Path(__file__).resolve().parents[1] / "examples"
TOL_DB = 0.05  # agreement tolerance with the oracle [dB]
K_WIDE = 16  # enough intervals that the examples' bounds never need gap filling


@pytest.fixture(scope="module")
def example():
    cache: dict[str, tuple] = {}

    def get(name: str):
        if name not in cache:
            problem = qs.load_spec(EXAMPLES / f"{name}.toml")
            cache[name] = (problem, qs.templates(problem))
        return cache[name]

    return get


# ---------------------------------------------------------------------------
# helpers
# ---------------------------------------------------------------------------

def _pieces(table: np.ndarray) -> np.ndarray:
    """(k, 2) NaN-padded table -> (m, 2) real intervals."""
    return table[~np.isnan(table[:, 0])]


def _well_formed(table: np.ndarray) -> bool:
    """(k, 2) table: pieces first, then NaN padding; each lo < hi; sorted; disjoint."""
    pad = np.isnan(table[:, 0])
    m = int(np.count_nonzero(~pad))
    if not np.array_equal(pad, np.isnan(table[:, 1])) or pad[:m].any():
        return False
    p = table[:m]
    return bool(np.all(p[:, 0] < p[:, 1]) and np.all(p[1:, 0] > p[:-1, 1]))


def _classify(table: np.ndarray, mag_db: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Fast-bound classification of mag_db and each point's distance to the nearest
    finite edge of the table."""
    inside = np.zeros(mag_db.shape, dtype=bool)
    dist = np.full(mag_db.shape, np.inf)
    for lo, hi in _pieces(table):
        inside |= (mag_db > lo) & (mag_db < hi)
        for edge in (lo, hi):
            if math.isfinite(edge):
                dist = np.minimum(dist, np.abs(mag_db - edge))
    return inside, dist


def _disagreement(table: np.ndarray, sw) -> str | None:
    """None if the fast table agrees with an oracle sweep, else a description."""
    inside, dist = _classify(table, sw.mag_db)
    bad = (inside != sw.forbidden) & (dist > TOL_DB)
    lo_w, hi_w = sw.window_db
    # outside the oracle's window nothing can change: no fast edge may lie there
    edges = _pieces(table).ravel()
    edges = edges[np.isfinite(edges)]
    stray = edges[(edges > hi_w + TOL_DB) | ((edges < lo_w - TOL_DB) & (not sw.clipped))]
    if not bad.any() and stray.size == 0:
        return None
    return (f"fast {np.round(_pieces(table), 3).tolist()} vs oracle "
            f"{[(round(a, 3), round(b, 3)) for a, b in mask_intervals(sw.mag_db, sw.forbidden)]}"
            f" (first mismatch at {sw.mag_db[bad][:1]} dB, stray edges {stray})")


# ---------------------------------------------------------------------------
# fast bounds against the brute-force oracle on the shipped examples
# ---------------------------------------------------------------------------

@pytest.mark.parametrize("name, n_phase", [("toolbox_1", 24), ("toolbox_2", 36),
                                           ("fip_paper", 24)])
def test_bounds_match_oracle(example, name, n_phase):
    """Every spec, every design frequency, n_phase phases; the oracle uses ALL template
    points, and so does the fast path (tracking: the spread search)."""
    problem, tpl = example(name)
    b = qs.bounds(problem, tpl, n_phase=n_phase, k_max=K_WIDE)
    assert all(_well_formed(t) for t in b.forbidden.reshape(-1, K_WIDE, 2))
    assert all(_well_formed(t) for t in b.spec_forbidden.reshape(-1, K_WIDE, 2))
    failures, checked, n_forbidden, n_allowed = [], 0, 0, 0
    for s_idx, spec in enumerate(problem.specs):
        for j, w in enumerate(tpl.omega):
            assert b.spec_active[s_idx, j] == spec.active(w)
            if not spec.active(w):
                assert np.all(np.isnan(b.spec_forbidden[s_idx, j]))
                continue
            for k, ph in enumerate(b.phase_deg):
                table = b.spec_forbidden[s_idx, j, k]
                # fewer than K_WIDE pieces: no gap was filled, the table is exact
                assert _pieces(table).shape[0] < K_WIDE
                sw = sweep_template(spec, tpl, j, float(ph))
                checked += 1
                n_forbidden += int(sw.forbidden.sum())
                n_allowed += int((~sw.forbidden).sum())
                msg = _disagreement(table, sw)
                if msg:
                    failures.append(f"{spec.name} ω={w:g} ψ={ph:g}: {msg}")
    assert not failures, f"{len(failures)} of {checked} disagree; " + "; ".join(failures[:3])
    assert n_forbidden > 0 and n_allowed > 0  # the comparison is not vacuous


def test_combined_bound_is_union_of_specs(example):
    """Bounds.forbidden is the union of the per-spec sets (allowed = intersection)."""
    problem, tpl = example("toolbox_1")
    b = qs.bounds(problem, tpl, n_phase=36, k_max=K_WIDE)
    mag = np.arange(-80.0, 80.0, 0.1)
    for j in range(b.omega.size):
        for k in range(0, 36, 5):
            union = np.zeros(mag.size, dtype=bool)
            for s_idx in range(len(problem.specs)):
                union |= _classify(b.spec_forbidden[s_idx, j, k], mag)[0]
            combined, dist = _classify(b.forbidden[j, k], mag)
            assert np.all((combined == union) | (dist < 1e-9))


def test_default_k_max_is_a_superset(example):
    """With k_max = 4, extra pieces are merged by filling gaps: only more is forbidden.
    (toolbox_1 at 100 rad/s has 6 stability pieces at some phases: 10 discrete gains.)"""
    problem, tpl = example("toolbox_1")
    wide = qs.bounds(problem, tpl, k_max=K_WIDE)
    narrow = qs.bounds(problem, tpl, k_max=4)
    n_pieces = np.sum(~np.isnan(wide.spec_forbidden[..., 0]), axis=-1)
    assert n_pieces.max() > 4  # the case really occurs
    mag = np.arange(-60.0, 60.0, 0.05)
    for s, j, k in zip(*np.nonzero(n_pieces > 4), strict=True):
        f_wide, _ = _classify(wide.spec_forbidden[s, j, k], mag)
        f_narrow, dist = _classify(narrow.spec_forbidden[s, j, k], mag)
        assert np.all(f_narrow[f_wide] | (dist[f_wide] < 1e-9))
        assert _pieces(narrow.spec_forbidden[s, j, k]).shape[0] == 4
    for table, ref in ((narrow.forbidden, wide.forbidden),):
        for j in range(table.shape[0]):
            for k in range(table.shape[1]):
                f_wide, _ = _classify(ref[j, k], mag)
                f_narrow, dist = _classify(table[j, k], mag)
                assert np.all(f_narrow[f_wide] | (dist[f_wide] < 1e-9))


# ---------------------------------------------------------------------------
# closed-form cases
# ---------------------------------------------------------------------------

def test_single_plant_stability_closed_form():
    """One plant, |L/(1+L)| <= W, ψ = −180°: L = −l, |T| = l/|1−l| > W for
    l in (W/(W+1), W/(W−1)) — the M-circle's extent along the negative real axis.
    At ψ = 0: l/(1+l) < 1 < W: nothing forbidden."""
    W = 1.2
    phase = np.array([-180.0, 0.0 - 360.0])
    t = spec_bound(qs.Spec.stability(W), np.array([1 + 0j]), np.array([1.0]), 1.0, 1.0, phase)
    lo, hi = 20 * math.log10(W / (W + 1)), 20 * math.log10(W / (W - 1))
    np.testing.assert_allclose(_pieces(t[0]), [[lo, hi]], atol=1e-9)
    assert _pieces(t[1]).size == 0


def test_single_plant_output_disturbance_closed_form():
    """|1/(1+L)| <= W with L = −l (ψ = −180°): |1−l| < 1/W is forbidden, i.e.
    l in (1 − 1/W, 1 + 1/W) (W > 1); W < 1 also forbids l < 1/W − 1 at ψ = 0."""
    phase = np.array([-180.0, -360.0])
    t = spec_bound(qs.Spec.output_disturbance(2.0), np.array([1 + 0j]), np.array([1.0]), 1.0,
                   1.0, phase)
    np.testing.assert_allclose(_pieces(t[0]), [[20 * math.log10(0.5), 20 * math.log10(1.5)]],
                               atol=1e-9)
    t = spec_bound(qs.Spec.output_disturbance(0.25), np.array([1 + 0j]), np.array([1.0]), 1.0,
                   1.0, phase)
    # ψ = 0: 1/(1+l) > 1/4 for l < 3: forbidden (0, 3) -> (−inf, 9.54) dB
    np.testing.assert_allclose(_pieces(t[1]), [[-np.inf, 20 * math.log10(3.0)]], atol=1e-9)


def test_control_effort_closed_form():
    """|G/(1+L)| <= W, one plant with |P0| = 1 at ψ = 0: l/(1+l) > W for
    l > W/(1−W) when W < 1; for W >= 1 never. (Small l is always allowed: G -> 0.)"""
    phase = np.array([-360.0])
    t = spec_bound(qs.Spec.control_effort(0.5), np.array([1 + 0j]), np.array([1.0]), 1.0, 1.0,
                   phase)
    np.testing.assert_allclose(_pieces(t[0]), [[0.0, np.inf]], atol=1e-9)  # 0.5/0.5 = 1 -> 0 dB
    t = spec_bound(qs.Spec.control_effort(1.5), np.array([1 + 0j]), np.array([1.0]), 1.0, 1.0,
                   phase)
    assert _pieces(t[0]).size == 0


# ---------------------------------------------------------------------------
# kernels
# ---------------------------------------------------------------------------

def _brute_union(intervals: list[tuple[float, float]]) -> list[list[float]]:
    """Union of closed intervals by sort-and-merge."""
    out: list[list[float]] = []
    for lo, hi in sorted(intervals):
        if out and lo <= out[-1][1]:
            out[-1][1] = max(out[-1][1], hi)
        else:
            out.append([lo, hi])
    return out


_ends = st.sampled_from([-np.inf, -3.0, -1.0, 0.0, 0.5, 1.0, 2.0, 2.5, 4.0, 7.0, np.inf])
_interval = st.one_of(
    st.tuples(_ends, _ends).map(lambda t: (min(t), max(t))),
    st.tuples(st.floats(-50, 50), st.floats(0, 20)).map(lambda t: (t[0], t[0] + t[1])),
    st.just((np.inf, np.inf)),  # empty
)


@settings(max_examples=200, deadline=None)
@given(rows=st.lists(st.lists(_interval, min_size=1, max_size=9), min_size=1, max_size=6),
       k_max=st.integers(1, 5))
def test_union_intervals_matches_brute_force(rows, k_max):
    n = max(len(r) for r in rows)
    lo = np.full((len(rows), n), np.inf)
    hi = np.full((len(rows), n), np.inf)
    for i, r in enumerate(rows):
        for m, (a, b) in enumerate(r):
            lo[i, m], hi[i, m] = a, b
    out = union_intervals(lo, hi, k_max)
    assert out.shape == (len(rows), k_max, 2)
    for i, r in enumerate(rows):
        exact = _brute_union([iv for iv in r if iv[0] < np.inf])
        got = _pieces(out[i]).tolist()
        assert np.all(np.isnan(out[i, len(got):]))  # NaN padding after the pieces
        if len(exact) <= k_max:
            assert got == exact
            continue
        # too many pieces: exactly k_max, a superset whose gaps are the largest true gaps
        assert len(got) == k_max
        assert got[0][0] == exact[0][0] and got[-1][1] == exact[-1][1]
        true_gaps = {(exact[g][1], exact[g + 1][0]) for g in range(len(exact) - 1)}
        kept = [(got[g][1], got[g + 1][0]) for g in range(k_max - 1)]
        assert set(kept) <= true_gaps
        lengths = sorted((b - a for a, b in true_gaps), reverse=True)
        assert sorted((b - a for a, b in kept), reverse=True) == lengths[:k_max - 1]


def test_union_intervals_ignores_hi_of_empty_intervals():
    """An empty interval is marked by lo = +inf; its hi must not leak into the union."""
    lo = np.array([[0.0, 5.0, np.inf]])
    hi = np.array([[1.0, 6.0, 3.0]])
    out = union_intervals(lo, hi, 4)
    assert _pieces(out[0]).tolist() == [[0.0, 1.0], [5.0, 6.0]]


_coef = st.one_of(
    st.just(0.0),
    st.tuples(st.sampled_from([-1.0, 1.0]), st.floats(-3, 3)).map(lambda t: t[0] * 10 ** t[1]),
    st.integers(-4, 4).map(float),
)


@settings(max_examples=200, deadline=None)
@given(a=_coef, b=_coef, c=_coef)
def test_quadratic_forbidden_matches_sign(a, b, c):
    """{l > 0 : a l² + 2 b l + c < 0}, checked by exact rational evaluation of the sign:
    on a log grid (nothing missed) and just inside/outside every reported edge."""
    lo, hi = quadratic_forbidden(np.array([a]), np.array([b]), np.array([c]), db=False)
    pieces = [(x, y) for x, y in zip(lo[0], hi[0], strict=True) if x < np.inf]
    for x, y in pieces:
        assert 0.0 <= x < y

    def value_exact(l: float) -> Fraction:
        L = Fraction(l)
        return Fraction(a) * L * L + 2 * Fraction(b) * L + Fraction(c)

    def forbidden_exact(l: float) -> bool:
        return value_exact(l) < 0

    def forbidden_fast(l: float) -> bool:
        return any(x < l < y for x, y in pieces)

    def near_edge(l: float) -> bool:
        return any(e > 0 and math.isfinite(e) and abs(l - e) <= 1e-6 * e
                   for p in pieces for e in p)

    probes = list(np.logspace(-9, 9, 109))
    for x, y in pieces:
        for e in (x, y):
            if 0 < e < np.inf:
                probes += [e * (1 - 1e-4), e * (1 + 1e-4)]
    for l in probes:
        # exactly on a root (e.g. a double root) the open set is ambiguous at one point
        if not near_edge(l) and value_exact(l) != 0:
            assert forbidden_fast(l) == forbidden_exact(l), (a, b, c, l, pieces)
    # dB form is the same set
    lo_db, hi_db = quadratic_forbidden(np.array([a]), np.array([b]), np.array([c]))
    pieces_db = [(p, q) for p, q in zip(lo_db[0], hi_db[0], strict=True) if p < np.inf]
    assert len(pieces_db) == len(pieces)
    for (x, y), (p, q) in zip(pieces, pieces_db, strict=True):
        assert p == pytest.approx(20 * math.log10(x) if x > 0 else -np.inf)
        assert q == pytest.approx(20 * math.log10(y) if y < np.inf else np.inf)


def test_quadratic_forbidden_all_sign_cases():
    """Hand cases, one per sign pattern (roots worked out by hand)."""
    cases = [
        # a > 0: (l−1)(l−4) = l² − 5l + 4 < 0 on (1, 4)
        ((1.0, -2.5, 4.0), [(1.0, 4.0)]),
        # a < 0: −(l−1)(l−4) < 0 outside [1, 4]
        ((-1.0, 2.5, -4.0), [(0.0, 1.0), (4.0, np.inf)]),
        # a < 0, no real roots: −l² − 1 < 0 everywhere
        ((-1.0, 0.0, -1.0), [(0.0, np.inf)]),
        # a = 0, b > 0: 2l − 4 < 0 on (0, 2)
        ((0.0, 1.0, -4.0), [(0.0, 2.0)]),
        # a = 0, b < 0: −2l + 4 < 0 on (2, inf)
        ((0.0, -1.0, 4.0), [(2.0, np.inf)]),
        # a = b = 0, c < 0: everywhere; c > 0: nowhere
        ((0.0, 0.0, -1.0), [(0.0, np.inf)]),
        ((0.0, 0.0, 1.0), []),
        # a > 0, both roots negative: (l+1)(l+2) never < 0 for l > 0
        ((1.0, 1.5, 2.0), []),
    ]
    for (a, b, c), expected in cases:
        lo, hi = quadratic_forbidden(np.array([a]), np.array([b]), np.array([c]), db=False)
        got = sorted((x, y) for x, y in zip(lo[0], hi[0], strict=True) if x < np.inf)
        np.testing.assert_allclose(np.array(got).reshape(-1, 2),
                                   np.array(expected).reshape(-1, 2), rtol=1e-12)


# ---------------------------------------------------------------------------
# properties on random templates
# ---------------------------------------------------------------------------

@st.composite
def _template(draw, min_size=1, max_size=10):
    """Relative template points τ e^{jθ}: |τ| within ±20 dB, θ within ±60°."""
    n = draw(st.integers(min_size, max_size))
    db = draw(st.lists(st.floats(-20, 20), min_size=n, max_size=n))
    deg = draw(st.lists(st.floats(-60, 60), min_size=n, max_size=n))
    return 10 ** (np.array(db) / 20) * np.exp(1j * np.deg2rad(deg))


def _contains(outer: np.ndarray, inner: np.ndarray, tol: float = 1e-7) -> bool:
    """Every interval of `inner` lies inside some interval of `outer` (per phase)."""
    for o, i in zip(outer, inner, strict=True):
        po = _pieces(o)
        for lo, hi in _pieces(i):
            if not np.any((po[:, 0] <= lo + tol) & (po[:, 1] >= hi - tol)):
                return False
    return True


PHASES_24 = -360.0 + 15.0 * np.arange(24)


@settings(max_examples=40, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(rel=_template(), w_db=st.floats(0.5, 12), tighter_db=st.floats(0.1, 6))
def test_tighter_stability_bound_forbids_more(rel, w_db, tighter_db):
    loose = 10 ** (w_db / 20)
    tight = 10 ** (max(0.01, w_db - tighter_db) / 20)
    k = rel.size + 1  # one interval per plant at most: no gap filling
    args = (rel, np.abs(rel), 1.0, 1.0, PHASES_24)
    t_loose = spec_bound(qs.Spec.stability(loose), *args, k_max=k)
    t_tight = spec_bound(qs.Spec.stability(tight), *args, k_max=k)
    assert _contains(t_tight, t_loose)


_kind_spec = st.sampled_from([
    qs.Spec.stability(1.3),
    qs.Spec.output_disturbance(0.7),
    qs.Spec.input_disturbance(0.4),
    qs.Spec.control_effort(2.0),
    qs.Spec.tracking(2.0, 1.0),  # δ = 2 (6 dB)
    qs.Spec.tracking(1.05, 1.0),  # δ = 1.05: narrow band
    qs.Spec.tracking(1.0, 1.5),  # δ < 1: everything forbidden
])


@settings(max_examples=40, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(spec=_kind_spec, rel=_template(1, 5), extra=_template(1, 3))
def test_adding_plants_never_shrinks_the_bound(spec, rel, extra):
    both = np.concatenate([rel, extra])
    k = 2 * both.size ** 2 + 2  # at most two pieces per plant or pair: no gap filling
    p0 = 0.8  # |P0|, so |P_i| = 0.8 τ_i
    small = spec_bound(spec, rel, p0 * np.abs(rel), p0, 1.0, PHASES_24, k_max=k)
    large = spec_bound(spec, both, p0 * np.abs(both), p0, 1.0, PHASES_24, k_max=k)
    assert all(_well_formed(t) for t in large) and all(_well_formed(t) for t in small)
    assert _contains(large, small)


def test_tracking_narrower_than_one_forbids_everything_with_identical_plants():
    """The counterexample hypothesis found for the property above: δ = 1/1.5 < 1 and
    the same plant twice, 2 dB above the nominal. Every loop is forbidden (the pair
    (i, i) has |T|/|T| = 1 > δ); the pair quadratics once left a gap where
    L_i = −1 (phase −180°, |l| = −2 dB)."""
    rel = np.array([10 ** (2.0 / 20)], complex)
    both = np.concatenate([rel, rel])
    bound = spec_bound(qs.Spec.tracking(1.0, 1.5), both, 0.8 * np.abs(both), 0.8, 1.0,
                       PHASES_24, k_max=10)
    for row in bound:
        assert _pieces(row).tolist() == [[-np.inf, np.inf]]


@settings(max_examples=15, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(spec=_kind_spec, rel=_template(2, 8), phase_index=st.integers(0, 23))
def test_random_templates_match_oracle(spec, rel, phase_index):
    p0 = 0.8 * np.exp(-0.3j)
    plants = rel * p0
    w, delta = spec_levels(spec, 1.0)
    ph = float(PHASES_24[phase_index])
    table = spec_bound(spec, rel, np.abs(plants), abs(p0), 1.0, np.array([ph]), k_max=K_WIDE)[0]
    assert _well_formed(table)
    sw = sweep(spec.kind, plants, p0, w, ph, delta=delta)
    assume(not sw.clipped)
    assert _disagreement(table, sw) is None


@pytest.mark.parametrize("rel", [
    np.array([1.0, 100.0 + 0j]),  # fewer plants than k_max
    np.array([1.0, 1.02 * np.exp(0.01j), 100.0, 98.0 * np.exp(-0.01j)]),
])
def test_multi_valued_bound_is_kept(rel):
    """Two clusters 40 dB apart with |L/(1+L)| <= 1.2 at ψ = −180°: each plant forbids
    l·τ in (−5.3, 15.6) dB (closed form above), so τ = 0 dB and τ = 40 dB give the
    disjoint pieces (−5.3, 15.6) and (−45.3, −24.4) dB; the oracle sees the same."""
    W = 1.2
    table = spec_bound(qs.Spec.stability(W), rel, np.abs(rel), 1.0, 1.0, np.array([-180.0]))[0]
    pieces = _pieces(table)
    assert pieces.shape[0] == 2
    lo, hi = 20 * math.log10(W / (W + 1)), 20 * math.log10(W / (W - 1))
    assert pieces[0, 0] == pytest.approx(lo - 40.0, abs=0.2)
    assert pieces[1, 1] == pytest.approx(hi, abs=0.2)
    sw = sweep("stability", rel, 1.0, W, -180.0)
    assert len(mask_intervals(sw.mag_db, sw.forbidden)) == 2
    assert _disagreement(table, sw) is None


# ---------------------------------------------------------------------------
# tracking: the spread search against the pair method and the oracle
# ---------------------------------------------------------------------------

def _track(rel: np.ndarray, delta: float, phase: np.ndarray, method: str = "search",
           k: int = K_WIDE) -> np.ndarray:
    """Tracking bound of upper/lower = δ for a relative template (|P0| = 1, ω = 1);
    method "search" (the spread search) or "quadratic" (every ordered pair)."""
    return spec_bound(qs.Spec.tracking(delta, 1.0), rel, np.abs(rel), 1.0, 1.0, phase,
                      k_max=k, method=method)


def _excess(a: np.ndarray, b: np.ndarray, span: float = 120.0) -> float:
    """Length [dB] of the set a minus the set b, (k, 2) tables, clipped to ±span dB.

    Where the template's own spread (at L0 -> 0) ties δ, the spread departs from δ
    like l² and rounding decides up to l ~ √eps, 160 dB below the template: there the
    pairs left (−inf, −297 dB) for |t| = {0, 1} dB at δ = 1 dB, and the spread search
    forbade (−inf, −172 dB) for |t| = {0, 16} dB at δ = 16 dB (both rounding)."""
    pa = np.clip(_pieces(a), -span, span)
    pb = np.clip(_pieces(b), -span, span)
    total = 0.0
    for lo, hi in pa:
        overlap = np.clip(np.minimum(hi, pb[:, 1]) - np.maximum(lo, pb[:, 0]), 0.0, None)
        total += (hi - lo) - float(overlap.sum())
    return total


def _minus(a: np.ndarray, b: np.ndarray) -> list[tuple[float, float]]:
    """The pieces of the set a minus the set b ((k, 2) tables), as (lo, hi) pairs."""
    out = []
    for lo, hi in _pieces(a):
        cuts = [(lo, hi)]
        for blo, bhi in _pieces(b):
            cuts = [piece for x, y in cuts
                    for piece in ((x, min(y, blo)), (max(x, bhi), y)) if piece[0] < piece[1]]
        out += cuts
    return out


def _max_t(rel: np.ndarray, mag_db: np.ndarray, phase_deg: float) -> np.ndarray:
    """max_i |L_i/(1 + L_i)| at |L0| = mag_db, by complex arithmetic."""
    L = (10 ** (mag_db / 20) * np.exp(1j * np.deg2rad(phase_deg)))[:, None] * rel[None, :]
    return np.abs(L / (1 + L)).max(axis=1)


def _spread_definition(rel: np.ndarray, mag_db: np.ndarray, phase_deg: float) -> np.ndarray:
    """max_i |T_i| / min_i |T_i| at |L0| = mag_db, by complex arithmetic (the oracle's
    definition, pointwise: |1 + L| keeps its digits down to 1e-16)."""
    L = (10 ** (mag_db / 20) * np.exp(1j * np.deg2rad(phase_deg)))[:, None] * rel[None, :]
    T = np.abs(L / (1 + L))
    return T.max(axis=1) / T.min(axis=1)


def _check_differences(fast: np.ndarray, ref: np.ndarray, phase_deg: float, excess) -> None:
    """Where the fast table and the reference disagree by more than 1e-7 dB, the
    definition decides: ``excess(mag_db)``, the relative excess value/limit − 1, must
    be positive inside the fast-only pieces and not positive inside the
    reference-only ones, both up to 1e-12 (at an exact tangency the excess is 1e-17
    over a 1e-7 dB stretch and rounding decides). Narrower differences are the
    rounding of an edge (the small root of a wide interval carries about 1e-9 dB)."""
    for pieces, sign in ((_minus(fast, ref), 1.0), (_minus(ref, fast), -1.0)):
        for lo, hi in pieces:
            lo, hi = max(lo, -150.0), min(hi, 150.0)
            if hi - lo < 1e-7:
                continue
            mag = np.linspace(lo, hi, 7)[1:-1]
            assert np.all(sign * excess(mag) > -1e-12), (phase_deg, lo, hi, sign)


def _assert_same_pieces(got: np.ndarray, want: np.ndarray, atol_db: float) -> None:
    """Per phase: the same number of pieces, equal infinities, finite edges within atol."""
    for g, w in zip(got, want, strict=True):
        pg, pw = _pieces(g), _pieces(w)
        assert pg.shape == pw.shape, (pg.tolist(), pw.tolist())
        assert np.array_equal(np.isinf(pg), np.isinf(pw)), (pg.tolist(), pw.tolist())
        fin = np.isfinite(pw)
        np.testing.assert_allclose(pg[fin], pw[fin], rtol=0.0, atol=atol_db)


PHASES_72 = -360.0 + 5.0 * np.arange(72)


@settings(max_examples=150, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(rel=_template(2, 12), delta_db=st.floats(0.01, 30.0))
def test_tracking_spread_contains_pairs_and_no_more(rel, delta_db):
    """The spread search forbids what every ordered pair forbids, and nothing more;
    where the two differ by more than 1e-7 dB, the definition (complex arithmetic)
    sides with the search. (Nearly identical plants, t = 1 and 1 + 1e-8 at δ = 28 dB:
    the pair quadratics lose the digits and forbid ±1.3e-7 dB around 0 dB, the search
    the true ±3.4e-9 dB.)"""
    delta = 10 ** (delta_db / 20)
    fast = _track(rel, delta, PHASES_24, k=64)
    ref = _track(rel, delta, PHASES_24, "quadratic", k=64)
    assert all(_well_formed(t) for t in fast)
    for f, r, ph in zip(fast, ref, PHASES_24, strict=True):
        _check_differences(f, r, ph, lambda m, ph=ph: _spread_definition(rel, m, ph) / delta - 1)


@pytest.mark.parametrize("seed", range(4))
def test_tracking_spread_matches_pairs_edge_by_edge(seed):
    """Random 40-point templates over ±30 dB and ±90°, δ from 0.1 to 20 dB: the same
    pieces at every one of 72 phases, edges within 1e-6 dB (the exact cells give the
    pair quadratic's own roots)."""
    rng = np.random.default_rng(seed)
    rel = 10 ** rng.uniform(-1.5, 1.5, 40) * np.exp(1j * rng.uniform(-1.6, 1.6, 40))
    rel[0] = 1.0  # the nominal
    n_pieces = 0
    for delta_db in (0.1, 1.0, 6.0, 20.0):
        fast = _track(rel, 10 ** (delta_db / 20), PHASES_72)
        ref = _track(rel, 10 ** (delta_db / 20), PHASES_72, "quadratic")
        _assert_same_pieces(fast, ref, 1e-6)
        n_pieces += int(np.sum(~np.isnan(ref[..., 0])))
    assert n_pieces > 72  # not vacuous


def test_pair_method_with_a_magnitude_ratio_equal_to_delta():
    """|t| = {0, 0 (at 8°), 1} dB and δ = 1 dB: the pair (2, 1) has κ = 0 and l₊ = 0
    at ψ = −240°, whose 0/0 once left a NaN end in the pair union and lost the piece
    (−inf, −6.53 dB) of the pair (2, 0) (the spread search found it; hypothesis found
    the case). The oracle sees both pieces."""
    rel = 10 ** (np.array([0.0, 0.0, 1.0]) / 20) * np.exp(1j * np.deg2rad([0.0, 8.0, 0.0]))
    delta = 10 ** (1.0 / 20)
    phase = np.array([-240.0])
    ref = _track(rel, delta, phase, "quadratic")
    _assert_same_pieces(_track(rel, delta, phase), ref, 1e-6)
    assert _pieces(ref[0]).shape[0] == 2 and ref[0, 0, 0] == -np.inf
    sw = sweep("tracking", rel, 1.0, 1.0, -240.0, delta=delta)
    assert len(mask_intervals(sw.mag_db, sw.forbidden)) == 2
    assert _disagreement(ref[0], sw) is None


def test_tracking_spread_two_plants_closed_form():
    """t = {1, 1/4} (inverse points w = 1 and 4), ψ = −180° so −L0 = l on the positive
    real axis: |T_1|/|T_2| = |4 − l|/|1 − l|. With δ = 2 the ratio exceeds 2 on
    (0, 2) (near w = 1) and its inverse on (3, 7) (near w = 4): a two-valued bound
    with the allowed gap (2, 3) dB-wise between 6.02 and 9.54 dB, and nothing above
    16.90 dB."""
    rel = np.array([1.0, 0.25 + 0j])
    for method in ("search", "quadratic"):
        t = _track(rel, 2.0, np.array([-180.0]), method)[0]
        want = [[-np.inf, 20 * math.log10(2.0)], [20 * math.log10(3.0), 20 * math.log10(7.0)]]
        np.testing.assert_allclose(_pieces(t), want, atol=1e-9)
    sw = sweep("tracking", rel, 1.0, 2.0, -180.0, delta=2.0)
    assert len(mask_intervals(sw.mag_db, sw.forbidden)) == 2
    assert _disagreement(t, sw) is None


def test_tracking_spread_finds_pieces_narrower_than_the_scan(monkeypatch):
    """A forbidden piece 0.002 dB wide between scan nodes 3 dB (or 200 dB) apart. Inverse
    points w = 1, 2 + 1e-3j and −3 + 40j; −L0 = l on the positive real axis (ψ = −180°);
    δ = 40/1.02e-3: near l = 2 the farthest point is 40.3 away, so the forbidden disk
    around w_2 has radius 1.028e-3 and cuts the ray over 2 ± 2.4e-4 (±0.001 dB). A sign
    scan would see its neighbouring nodes allowed; the chord enclosure splits the cell
    and finds the piece. The result does not depend on the scan spacing."""
    w = np.array([1.0, 2.0 + 1e-3j, -3.0 + 40.0j])
    rel = 1.0 / w
    phase = np.array([-180.0])
    delta = 40.0 / 1.02e-3
    ref = _track(rel, delta, phase, "quadratic")[0]
    pieces = _pieces(ref)
    at_2 = pieces[(pieces[:, 0] < 20 * math.log10(2.0)) & (pieces[:, 1] > 20 * math.log10(2.0))]
    assert at_2.shape[0] == 1 and at_2[0, 1] - at_2[0, 0] < 0.005
    for scan_db in (0.5, 3.0, 200.0):
        monkeypatch.setattr(raysearch, "_SEARCH_SCAN_DB", scan_db)
        _assert_same_pieces(_track(rel, delta, phase), ref[None], 1e-6)


def test_search_settles_undecided_cells_exactly(monkeypatch):
    """With a refinement tolerance of 30 dB every undecided cell of the first scan goes
    straight to the exact candidate step (nearest points within d + 2|S|, farthest
    hull vertices beyond D − 2|S|): the bounds are still the reference's, tracking
    and stability, on random 30-point templates."""
    rng = np.random.default_rng(11)
    monkeypatch.setattr(raysearch, "_SEARCH_TOL_DB", 30.0)
    for _ in range(3):
        rel = 10 ** rng.uniform(-1.0, 1.0, 30) * np.exp(1j * rng.uniform(-1.2, 1.2, 30))
        for spec in (qs.Spec.tracking(1.5, 1.0), qs.Spec.tracking(4.0, 1.0),
                     qs.Spec.stability(1.3)):
            args = (spec, rel, np.abs(rel), 1.0, 1.0, PHASES_72)
            # the default tolerance is read when the search is called
            fast = bmod._spec_bound_linear(*args, K_WIDE, None, "search")
            ref = bmod._spec_bound_linear(*args, K_WIDE, None, "quadratic")
            with np.errstate(divide="ignore"):
                _assert_same_pieces(20 * np.log10(fast), 20 * np.log10(ref), 1e-6)


def test_tracking_spread_edges_of_a_wide_interval():
    """Two plants of equal gain 43° apart, δ = 0.0117 dB: the forbidden interval runs
    from −54.6 to +54.6 dB, and its small root keeps only ~1e-7 dB of precision when
    expanded about the interval's vertex; after the search's last expansion about
    each end, the definition (complex arithmetic) changes sign within 1e-9 dB of
    both edges."""
    rel = np.exp(1j * np.deg2rad([0.0, 43.0]))
    delta = 10 ** (0.01171875 / 20)
    t = _pieces(_track(rel, delta, np.array([-285.0]))[0])
    assert t.shape == (1, 2) and t[0, 0] < -50 and t[0, 1] > 50
    for edge, inside in ((t[0, 0], +1e-9), (t[0, 1], -1e-9)):
        spread = _spread_definition(rel, np.array([edge + inside, edge - inside]), -285.0)
        assert spread[0] > delta > spread[1], (edge, spread - delta)


def test_tracking_spread_multi_valued_matches_oracle():
    """Inverse points 100, 106, 112 on the ray of ψ = −180° and 103 + 3j, 109 + 3j beside
    it, δ = 4: forbidden near each of the three on the ray (the nearest distance drops
    below a quarter of the farthest), allowed at 103 and 109 (nearest 3, farthest 9)
    and near 0 (own spread 1.12 < 4): three pieces at one phase. The spread search,
    the pairs and the oracle see the same ones."""
    w = np.array([100.0, 106.0, 112.0, 103.0 + 3j, 109.0 + 3j])
    rel = 1.0 / w
    phase = np.array([-180.0, -179.0])
    fast = _track(rel, 4.0, phase)
    _assert_same_pieces(fast, _track(rel, 4.0, phase, "quadratic"), 1e-6)
    assert _pieces(fast[0]).shape[0] == 3
    for k, ph in enumerate(phase):
        sw = sweep("tracking", rel, 1.0, 4.0, float(ph), delta=4.0)
        assert len(mask_intervals(sw.mag_db, sw.forbidden)) == _pieces(fast[k]).shape[0]
        assert _disagreement(fast[k], sw) is None


def test_tracking_spread_identical_plants():
    """Copies of a plant change neither max|T| nor min|T|: a template with repeats has
    the bound of its distinct points; all-identical plants forbid nothing (δ >= 1)."""
    rng = np.random.default_rng(5)
    rel = 10 ** rng.uniform(-0.5, 0.5, 6) * np.exp(1j * rng.uniform(-0.5, 0.5, 6))
    repeated = np.concatenate([rel, rel[[0, 0, 3, 5, 5, 5]]])
    np.testing.assert_array_equal(_track(repeated, 1.3, PHASES_24), _track(rel, 1.3, PHASES_24))
    same = np.full(7, 1.2 * np.exp(0.3j))
    assert np.all(np.isnan(_track(same, 1.0001, PHASES_24)))


@pytest.mark.parametrize("rel", [
    np.array([1.0, 2.0, 0.5, 3.0 + 0j]),  # gain uncertainty only: collinear w
    np.exp(1j * np.linspace(-1.0, 1.0, 30)),  # delay only: every point on the hull
])
def test_tracking_spread_degenerate_hulls(rel):
    """Collinear inverse templates (Qhull fails; the segment's two ends are the hull)
    and templates whose every point is a hull vertex give the pair method's bound."""
    for delta_db in (0.5, 3.0):
        d = 10 ** (delta_db / 20)
        _assert_same_pieces(_track(rel, d, PHASES_72), _track(rel, d, PHASES_72, "quadratic"),
                            1e-6)


def test_tracking_spread_narrower_than_one_and_one():
    """upper < lower (δ < 1) forbids every loop, with one plant or many; δ = 1 exactly
    forbids every loop of two distinct plants (the ratio exceeds 1 except where all
    distances tie)."""
    for rel in (np.array([1.0 + 0j]), np.array([1.0, 1.0 + 0j]), np.array([1.0, 2.0j])):
        t = _track(rel, 0.99, PHASES_24)
        assert np.all(t[:, 0, 0] == -np.inf) and np.all(t[:, 0, 1] == np.inf)
        assert np.all(np.isnan(t[:, 1:]))
    t = _track(np.array([1.0, 2.0j]), 1.0, PHASES_24)
    assert np.all(t[:, 0, 0] == -np.inf) and np.all(t[:, 0, 1] == np.inf)


def test_tracking_spread_lightly_damped_family():
    """P = 1/(s² + 2ζω_n s + ω_n²), ω_n in [0.9, 1.1], ζ in [1e-4, 1e-2], at ω = 1: the
    plant with ω_n = 1, ζ = 1e-4 has |P| = 5,000 (74 dB above the rest of the template).
    Spread search, pairs and oracle agree at every phase."""
    text = """
name = "resonant"
[plant]
num = ["1"]
den = ["1", "2*z*wn", "wn**2"]
[plant.parameters]
wn = { nominal = 1.05, min = 0.9, max = 1.1 }
z = { nominal = 0.01, min = 0.0001, max = 0.01 }
[templates]
points = 5
[frequencies]
design = [1.0]
[[specs]]
type = "tracking"
upper = 1.5
lower = 1.0
"""
    problem = qs.loads_spec(text)
    tpl = qs.templates(problem)
    assert np.abs(tpl.response[:, 0]).max() > 1e3  # the resonance is in the template
    fast = qs.bounds(problem, tpl, n_phase=24, k_max=K_WIDE)
    ref = qs.bounds(problem, tpl, n_phase=24, k_max=K_WIDE, pairs="all")
    _assert_same_pieces(fast.spec_forbidden[0, 0], ref.spec_forbidden[0, 0], 1e-6)
    for k, ph in enumerate(fast.phase_deg):
        sw = sweep_template(problem.specs[0], tpl, 0, float(ph))
        assert _disagreement(fast.spec_forbidden[0, 0, k], sw) is None


def test_tracking_spread_infinite_zero_and_nan_responses():
    """A plant pole on the jω axis (t = inf) has T = 1 for every loop: the bound is the
    limit of a huge finite plant, which the oracle can evaluate. A plant zero there
    (t = 0) has T = 0 beside nonzero T: every loop is forbidden, as the oracle says. A
    NaN template point is an error, never a silently dropped plant."""
    base = np.array([1.0, 0.8 * np.exp(0.2j), 1.3 * np.exp(-0.1j)])
    with_inf = np.append(base, np.inf + 0j)
    huge = np.append(base, 1e12 * np.exp(0.7j))
    t_inf = _track(with_inf, 1.5, PHASES_24)
    _assert_same_pieces(t_inf, _track(huge, 1.5, PHASES_24), 1e-6)
    _assert_same_pieces(t_inf, _track(huge, 1.5, PHASES_24, "quadratic"), 1e-6)
    for k in (0, 6, 12):
        sw = sweep("tracking", huge, 1.0, 1.5, float(PHASES_24[k]), delta=1.5)
        assert _disagreement(t_inf[k], sw) is None
    t0 = _track(np.append(base, 0.0), 1.5, PHASES_24)
    assert np.all(t0[:, 0, 0] == -np.inf) and np.all(t0[:, 0, 1] == np.inf)
    # the definition, directly (the oracle's window needs min|t| > 0)
    L0 = np.geomspace(1e-6, 1e6, 13)[:, None] * np.exp(-1j * np.pi / 3)
    L = L0 * np.append(base, 0.0)[None, :]
    T = np.abs(L / (1 + L))
    with np.errstate(divide="ignore"):
        assert np.all(T.max(axis=1) / T.min(axis=1) > 1.5)
    with pytest.raises(ValueError, match="NaN"):
        _track(np.append(base, np.nan), 1.5, PHASES_24)


def test_tracking_spread_on_the_examples_matches_pairs(example):
    """toolbox_2 (100 plants) and fip_paper (1,024 plants): the default bounds of the
    tracking spec equal its all-pairs bounds piece by piece (36 phases; toolbox_2 at
    every tracking frequency; fip_paper at three of them, one on a 6x finer phase grid,
    skipping ω = 1 rad/s, whose 54x finer grid makes the O(n²) pairs, a million per
    phase, take minutes)."""
    for name in ("toolbox_2", "fip_paper"):
        problem, tpl = example(name)
        s = [sp.kind for sp in problem.specs].index("tracking")
        tracking = replace(problem, specs=(problem.specs[s],))
        if name == "fip_paper":
            tracked = np.flatnonzero(problem.specs[s].active(tpl.omega) &
                                     (fine_factors(tpl.relative(), 36) <= 6))
            keep = tracked[np.unique(np.linspace(0, tracked.size - 1, 3).round().astype(int))]
            assert np.any(fine_factors(tpl.relative(), 36)[keep] > 1)
            tpl = replace(tpl, omega=tpl.omega[keep], response=tpl.response[:, keep])
        fast = qs.bounds(tracking, tpl, n_phase=36, k_max=K_WIDE)
        ref = qs.bounds(tracking, tpl, n_phase=36, k_max=K_WIDE, pairs="all")
        assert fast.spec_active[0].any()
        for j in np.flatnonzero(fast.spec_active[0]):
            _assert_same_pieces(fast.spec_forbidden[0, j], ref.spec_forbidden[0, j], 1e-6)


def test_pairs_option_is_checked():
    problem = qs.loads_spec(_FIXED_PLANT.format(specs="""
[[specs]]
type = "tracking"
upper = 2.0
lower = 1.0
"""))
    with pytest.raises(ValueError, match="pairs"):
        qs.bounds(problem, pairs="auto")
    with pytest.raises(ValueError, match="method"):
        spec_bound(qs.Spec.stability(1.2), np.ones(2, complex), np.ones(2), 1.0, 1.0,
                   PHASES_24, method="pairs")
    with pytest.raises(ValueError, match="pair_rows"):
        spec_bound(qs.Spec.tracking(2.0, 1.0), np.ones(2, complex), np.ones(2), 1.0, 1.0,
                   PHASES_24, pair_rows=np.arange(2))



# ---------------------------------------------------------------------------
# stability: the nearest-point search against the per-plant quadratics
# ---------------------------------------------------------------------------

@settings(max_examples=100, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(rel=_template(1, 12), w_db=st.floats(0.01, 20.0))
def test_stability_search_contains_per_plant_and_no_more(rel, w_db):
    """|L/(1+L)| <= W, W > 1: the nearest-point search forbids what the per-plant
    quadratics forbid, and nothing more; where they differ by more than 1e-7 dB, the
    definition decides."""
    spec = qs.Spec.stability(10 ** (w_db / 20))
    args = (rel, np.abs(rel), 1.0, 1.0, PHASES_24)
    fast = spec_bound(spec, *args, k_max=64)
    ref = spec_bound(spec, *args, k_max=64, method="quadratic")
    assert all(_well_formed(t) for t in fast)
    level = 10 ** (w_db / 20)

    for f, r, ph in zip(fast, ref, PHASES_24, strict=True):
        _check_differences(f, r, ph, lambda m, ph=ph: _max_t(rel, m, ph) / level - 1)


@pytest.mark.parametrize("name", ["toolbox_1", "toolbox_2", "fip_paper", "two_mass_acc"])
def test_stability_search_on_the_examples_matches_per_plant(example, name):
    """The shipped examples (toolbox_1: up to 10 pieces per phase at 100 rad/s from
    its discrete gains): the same forbidden set as the per-plant kernel at 72 phases
    and every design frequency; where they differ by more than 1e-7 dB, the
    definition decides (:func:`_check_differences`). two_mass_acc's template is real
    (P = k/(s²(s² + 2k))), so with W = 2 the rays at −30° and −150° are tangent to
    every plant's circle at once: max|T| − W is −1e-16 to −2e-33 over those pieces
    (40-digit arithmetic), and the two methods' rounding leaves 1e-6 to 1e-3 dB of
    different pieces there."""
    problem, tpl = example(name)
    spec = [s for s in problem.specs if s.kind == "stability"][0]
    rel = tpl.relative()
    n_pieces, n_same = 0, 0
    for j, w in enumerate(tpl.omega):
        args = (rel[:, j], np.abs(tpl.response[:, j]), float(abs(tpl.nominal[j])), float(w),
                PHASES_72)
        level = float(spec.upper_mag(w))
        fast = spec_bound(spec, *args, k_max=K_WIDE)
        ref = spec_bound(spec, *args, k_max=K_WIDE, method="quadratic")
        for f, r, ph in zip(fast, ref, PHASES_72, strict=True):
            _check_differences(f, r, ph, lambda m, ph=ph, j=j, level=level:
                               _max_t(rel[:, j], m, ph) / level - 1)
            n_same += int(np.array_equal(np.isnan(f), np.isnan(r)))
        n_pieces += int(np.sum(~np.isnan(ref[..., 0])))
    assert n_pieces > 0
    assert n_same >= 0.99 * tpl.omega.size * 72  # the pieces themselves agree almost always


def test_stability_search_special_points():
    """A plant pole on the jω axis (t = inf: T = 1 < W) and a plant zero (t = 0: T = 0)
    forbid nothing themselves; the rest of the template keeps its bound. NaN: error.
    W <= 1 keeps the per-plant kernel (its forbidden set is unbounded above)."""
    base = np.array([1.0, 0.8 * np.exp(0.2j), 1.3 * np.exp(-0.1j)])
    spec = qs.Spec.stability(1.2)

    def bound(rel, method="search"):
        return spec_bound(spec, rel, np.abs(rel), 1.0, 1.0, PHASES_24, k_max=K_WIDE,
                          method=method)

    ref = bound(base)
    np.testing.assert_array_equal(bound(np.append(base, [np.inf, 0.0])), ref)
    _assert_same_pieces(ref, bound(base, "quadratic"), 1e-6)
    with pytest.raises(ValueError, match="NaN"):
        bound(np.append(base, np.nan))
    low = qs.Spec.stability((np.array([1.8]), np.array([1.0, 1.0])))  # |W(j2)| = 0.80
    args = (low, base, np.abs(base), 1.0, 2.0, PHASES_24)
    np.testing.assert_array_equal(spec_bound(*args), spec_bound(*args, method="quadratic"))
    assert np.all(np.nanmax(spec_bound(*args)[..., 1], axis=1) == np.inf)  # unbounded above

# ---------------------------------------------------------------------------
# chunking
# ---------------------------------------------------------------------------

_CHUNK_SPECS = [
    qs.Spec.stability(1.2),  # α, γ > 0 for every plant: in-place convex kernel
    qs.Spec.output_disturbance(0.5),  # α > 0 > γ: union (0, max)
    qs.Spec.input_disturbance(2.0),  # |P| within ±20 dB of 2: both classes
    qs.Spec.control_effort(1.0),  # α < 0 for some plants: general root cases
    qs.Spec.tracking(2.0, 1.0),  # δ > 1: monic pair kernel
    qs.Spec.tracking(1.0, 2.0),  # δ < 1: general pair kernel
]


def test_chunking_invariance(example, monkeypatch):
    """Tiny blocks (many plant and phase blocks, the 32-part merge path) give the
    same bounds as the default block size, for every kernel (the quadratic ones and
    the searches, whose farthest-point evaluation is blocked too)."""
    problem, tpl = example("toolbox_2")
    ref = qs.bounds(problem, tpl, n_phase=12, k_max=K_WIDE, pairs="all")
    ref_search = qs.bounds(problem, tpl, n_phase=12, k_max=K_WIDE)
    rng = np.random.default_rng(3)
    rel = 10 ** (rng.uniform(-1, 1, 1500)) * np.exp(1j * rng.uniform(-1, 1, 1500))
    phases = PHASES_24[::2]

    def per_spec():
        out = []
        for method in ("quadratic", "search"):
            for s in _CHUNK_SPECS:
                r = rel[:60] if s.kind == "tracking" and method == "quadratic" else rel
                out.append(spec_bound(s, r, 2.0 * np.abs(r), 2.0, 1.0, phases, k_max=K_WIDE,
                                      method=method))
        return out

    ref_specs = per_spec()
    monkeypatch.setattr(intervals, "BLOCK_ELEMENTS", 40)
    small = qs.bounds(problem, tpl, n_phase=12, k_max=K_WIDE, pairs="all")
    np.testing.assert_array_equal(small.spec_forbidden, ref.spec_forbidden)
    np.testing.assert_array_equal(small.forbidden, ref.forbidden)
    small = qs.bounds(problem, tpl, n_phase=12, k_max=K_WIDE)
    np.testing.assert_array_equal(small.spec_forbidden, ref_search.spec_forbidden)
    for got, want in zip(per_spec(), ref_specs, strict=True):
        np.testing.assert_array_equal(got, want)
    assert any(_pieces(t).size for t in ref_specs[0])  # not vacuous


# ---------------------------------------------------------------------------
# margin_db
# ---------------------------------------------------------------------------

def test_margin_db_at_nodes_matches_oracle(example):
    """At phase nodes: sign agrees with the oracle, and |margin| is the distance to the
    oracle's nearest classification change."""
    problem, tpl = example("toolbox_2")
    b = qs.bounds(problem, tpl, n_phase=72)
    for spec in problem.specs:
        for j, w in enumerate(tpl.omega):
            if not spec.active(w):
                continue
            for k in range(0, 72, 9):
                ph = float(b.phase_deg[k])
                sw = sweep_template(spec, tpl, j, ph)
                m = b.margin_db(w, sw.mag_db, ph, spec=spec.name)
                m_idx = b.margin_db(j, sw.mag_db, ph + 720.0, spec=spec.name, by_index=True)
                np.testing.assert_array_equal(m, m_idx)  # any unwrapping, by index
                clear = np.abs(m) > TOL_DB
                assert np.all((m[clear] < 0) == sw.forbidden[clear]), (spec.name, w, ph)
                change = sw.mag_db[np.flatnonzero(np.diff(sw.forbidden.astype(int)))] + 0.005
                if change.size:
                    d = np.min(np.abs(sw.mag_db[:, None] - change[None, :]), axis=1)
                    np.testing.assert_allclose(np.abs(m), d, atol=TOL_DB)
                else:
                    assert np.all(np.isinf(m))
    assert b.margin_db(tpl.omega[0], 200.0, -180.0) == pytest.approx(
        200.0 - b.lowest_allowed_db(0)[180 // 5])  # far above every bound


def test_margin_db_between_nodes_is_conservative(example):
    """Between phase nodes the forbidden set is the union of both nodes' sets: the
    margin never exceeds either node's margin, and oracle-forbidden loops are reported
    forbidden (up to the second-order phase-interpolation error, well below TOL_DB on
    a 1° grid)."""
    problem, tpl = example("toolbox_2")
    b = qs.bounds(problem, tpl)  # 360 phases
    rng = np.random.default_rng(7)
    for spec in problem.specs:
        for j, w in enumerate(tpl.omega):
            if not spec.active(w):
                continue
            for k in rng.integers(0, 360, 4):
                ph = float(b.phase_deg[k]) + float(rng.uniform(0.05, 0.95))
                sw = sweep_template(spec, tpl, j, ph)
                m = b.margin_db(w, sw.mag_db, ph, spec=spec.name)
                m0 = b.margin_db(w, sw.mag_db, b.phase_deg[k], spec=spec.name)
                m1 = b.margin_db(w, sw.mag_db, b.phase_deg[(k + 1) % 360], spec=spec.name)
                assert np.all(m <= np.minimum(m0, m1) + 1e-12)
                assert np.all(m[sw.forbidden] <= TOL_DB), (spec.name, w, ph)


def test_margin_db_union_of_bracketing_nodes_by_construction():
    """A hand-made two-node table: between nodes the forbidden set is the union."""
    phase = -360.0 + 45.0 * np.arange(8)
    table = np.full((1, 8, 2, 2), np.nan)
    table[0, :, 0] = [0.0, 10.0]  # every node forbids (0, 10) dB
    table[0, 1, 0] = [5.0, 20.0]  # node 1 (−315°) forbids (5, 20) dB instead
    b = qs.Bounds(omega=np.array([1.0]), phase_deg=phase, forbidden=table, spec_names=("s",),
                  spec_forbidden=table[None], spec_active=np.ones((1, 1), bool), infeasible=(),
                  nominal_response=np.array([1 + 0j]))
    # at −330° (between nodes 0 and 1): union (0, 20); 15 dB is 5 dB inside
    assert b.margin_db(1.0, 15.0, -330.0) == pytest.approx(-5.0)
    assert b.margin_db(1.0, 25.0, -330.0) == pytest.approx(5.0)
    assert b.margin_db(1.0, 2.0, -315.0) == pytest.approx(3.0)  # on node 1: only (5, 20)
    assert b.margin_db(1.0, 2.0, 45.0) == pytest.approx(3.0)  # same node, other winding


# ---------------------------------------------------------------------------
# infeasibility
# ---------------------------------------------------------------------------

_FIXED_PLANT = """
name = "tiny"
[plant]
num = ["k"]
den = ["1", "1"]
[plant.parameters]
k = {{ nominal = 1.0, min = 1.0, max = 2.0 }}
[templates]
points = 3
[frequencies]
design = [0.5, 2.0]
{specs}
"""


def test_tracking_upper_below_lower_is_infeasible(example):
    """upper = 1/(s+1), lower = 0.8: |upper(jω)| = 1/√(1+ω²) drops below 0.8 above
    ω = 0.75, so the band is negative at ω = 2 (infeasible there, reported with its
    reason) and positive at ω = 0.5."""
    text = _FIXED_PLANT.format(specs="""
[[specs]]
type = "tracking"
upper = { num = [1.0], den = [1.0, 1.0] }
lower = 0.8
""")
    problem = qs.loads_spec(text)
    b = qs.bounds(problem, n_phase=24)
    # |upper(j0.5)| = 1/sqrt(1.25) = 0.894 > 0.8; |upper(j2)| = 1/sqrt(5) = 0.447 < 0.8
    bad = {(i.spec, i.omega) for i in b.infeasible}
    assert bad == {("tracking", 2.0)}
    reason = [i.reason for i in b.infeasible if i.spec == "tracking"][0]
    assert "below" in reason
    j = b.frequency_index(2.0)
    assert np.all(b.spec_forbidden[0, j, :, 0, 0] == -np.inf)
    assert np.all(b.spec_forbidden[0, j, :, 0, 1] == np.inf)
    assert np.all(b.margin_db(2.0, np.linspace(-100, 100, 11), -90.0) < 0)


def test_single_plant_tracking():
    """One plant: |T|/|T| = 1, allowed for δ >= 1, forbidden everywhere for δ < 1."""
    rel = np.array([1.0 + 0j])
    args = (rel, np.abs(rel), 1.0, 1.0, PHASES_24)
    assert np.all(np.isnan(spec_bound(qs.Spec.tracking(2.0, 1.0), *args)))
    t = spec_bound(qs.Spec.tracking(1.0, 2.0), *args)
    assert np.all(t[:, 0, 0] == -np.inf) and np.all(t[:, 0, 1] == np.inf)
    # two identical plants: the ratio is 1 everywhere, even through L = −1 at ψ = −180°
    # (a tangent pair quadratic there must not leave a zero-width piece)
    rel2 = np.array([1.0 + 0j, 1.0 + 0j])
    t = spec_bound(qs.Spec.tracking(2.0, 1.0), rel2, np.abs(rel2), 1.0, 1.0, PHASES_24)
    assert np.all(np.isnan(t))


def test_specs_that_together_forbid_everything_are_reported():
    """P = k/(s+1), k in [1, 2], so |P_i| <= 2. Output disturbance |1/(1+L)| <= 0.5
    needs |1+L_i| >= 2, so |L_i| >= 1; control effort |G/(1+L)| = |L_i/(1+L_i)|/|P_i|
    <= 0.2 needs |L_i/(1+L_i)| <= 0.4, so |L_i| <= 0.4(1+|L_i|), |L_i| <= 2/3. Together:
    nothing is allowed, at every phase and frequency. Neither alone forbids everything
    (a control-effort bound never does: G -> 0 as |L0| -> 0)."""
    text = _FIXED_PLANT.format(specs="""
[[specs]]
type = "output_disturbance"
bound = 0.5
[[specs]]
type = "control_effort"
bound = 0.2
""")
    problem = qs.loads_spec(text)
    b = qs.bounds(problem, n_phase=24)
    assert {(i.spec, i.omega) for i in b.infeasible} == {("all specs", 0.5), ("all specs", 2.0)}
    for s_idx in range(2):
        assert not np.all(b.spec_forbidden[s_idx, :, :, 0, 0] == -np.inf) or \
            not np.all(b.spec_forbidden[s_idx, :, :, 0, 1] == np.inf)
    # the oracle agrees: every grid magnitude forbidden by one spec or the other
    tpl = qs.templates(problem)
    for j in range(tpl.omega.size):
        for ph in (-300.0, -180.0, -45.0):
            sw = [sweep_template(s, tpl, j, ph) for s in problem.specs]
            mag = np.arange(-60.0, 60.0, 0.01)
            forb = np.zeros(mag.size, dtype=bool)
            for x in sw:
                f = np.interp(mag, x.mag_db, x.forbidden.astype(float)) > 0.5
                f |= (mag < x.mag_db[0]) & x.forbidden[0]
                f |= (mag > x.mag_db[-1]) & x.forbidden[-1]
                forb |= f
            assert forb.all()


# ---------------------------------------------------------------------------
# template boundary
# ---------------------------------------------------------------------------

def test_template_boundary_keeps_hull_vertices(example):
    """Every convex-hull vertex of the template (Nichols coordinates) is a boundary point."""
    from scipy.spatial import ConvexHull

    for name in ("toolbox_1", "fip_paper"):
        _, tpl = example(name)
        rel = tpl.relative()
        for j in range(rel.shape[1]):
            r = rel[:, j]
            idx = set(template_boundary(r).tolist())
            pts = np.column_stack([np.angle(r), np.log(np.abs(r))])
            pts = pts / np.ptp(pts, axis=0)
            hull = ConvexHull(pts)
            # duplicates of a hull vertex: at least one copy must be kept
            for v in hull.vertices:
                same = np.flatnonzero(np.all(np.abs(pts - pts[v]) < 1e-9, axis=1))
                assert idx.intersection(same.tolist()), (name, j, v)


# ---------------------------------------------------------------------------
# finer phase grids where the template is narrow (Bounds.fine)
# ---------------------------------------------------------------------------

# The DC motor k·a/(s(s + a)), k, a in [1, 10] (Nataraj & Tharewal 2007, the
# corpus's dcmotor_corridor): at 10⁻³ rad/s the template spans 0.05° of phase and
# the tracking band 1.5/(s + 1.5) over 1/(s + 1)² is 7·10⁻⁶ dB wide.
_NARROW = """
name = "narrow"
[plant]
num = ["k*a"]
den = ["1", "a", "0"]
[plant.parameters]
k = { nominal = 1.0, min = 1.0, max = 10.0 }
a = { nominal = 1.0, min = 1.0, max = 10.0 }
[templates]
method = "grid"
points = 4
[frequencies]
design = [0.001, 1.0]
[[specs]]
type = "stability"
bound = 1.2
[[specs]]
type = "tracking"
upper = { num = [1.5], den = [1, 1.5] }
lower = { num = [1], den = [1, 2, 1] }
band = [0.0, 60.0]
[controller]
real_zeros = 1
real_poles = 1
"""


def test_fine_grid_only_where_the_template_is_narrow_and_equal_to_a_fine_uniform_grid():
    """Oracle: the same bounds computed directly on the uniform grid of n_phase·r
    nodes (fine=False). The coarse tables are every r-th fine node."""
    from qftsynth.qft.bounds import bounds, fine_factors

    problem = qs.loads_spec(_NARROW)
    tpl = qs.templates(problem)
    r = fine_factors(tpl.relative(), 360)
    assert r[1] == 1 and r[0] > 50  # 1 rad/s: the template spans tens of degrees
    b = bounds(problem, tpl)
    assert b.fine[1] is None and b.fine[0].shape[0] == 360 * r[0]
    direct = bounds(problem, qs.templates(problem, tpl.omega[:1]), n_phase=360 * int(r[0]),
                    fine=False)
    np.testing.assert_array_equal(b.fine[0], direct.forbidden[0])
    np.testing.assert_array_equal(b.forbidden[0], direct.forbidden[0][::r[0]])
    coarse = bounds(problem, tpl, fine=False)
    np.testing.assert_array_equal(b.forbidden, coarse.forbidden)
    assert not coarse.fine


def test_margin_db_reads_the_fine_grid_and_finds_the_narrow_window():
    """At 10⁻³ rad/s a moderate |L0| is allowed only in a window of a few
    hundredths of a degree near −90°: the 1° grid forbids every magnitude below
    86 dB there, the fine grid allows 61.5 dB, as the 36,000-phase grid of
    ``python benchmarks/phase_window.py`` finds on the same 100-plant template."""
    from qftsynth.qft.bounds import bounds

    problem = qs.loads_spec(_NARROW.replace("points = 4", "points = 10"))
    tpl = qs.templates(problem)
    fine, coarse = bounds(problem, tpl), bounds(problem, tpl, fine=False)
    # ±2° around the nominal plant's phase, as benchmarks/phase_window.py (off the
    # 1° nodes themselves, where the coarse table is exact)
    phases = np.degrees(np.angle(tpl.nominal[0])) + np.linspace(-2.0, 2.0, 8001)

    def lowest(b):
        for mag in np.arange(0.0, 140.0, 0.5):
            if np.any(b.margin_db(0, np.full(phases.size, mag), phases, by_index=True) >= 0):
                return mag
        return np.inf

    lo_fine, lo_coarse = lowest(fine), lowest(coarse)
    assert lo_coarse >= 86.0 and lo_fine <= 62.0
    # the window is real: the fine answer is where a direct exact computation at that
    # phase allows it (every plant's |T| within the band, spread ≤ δ)
    m = fine.margin_db(0, np.full(phases.size, lo_fine), phases, by_index=True)
    ph = phases[np.argmax(m)]
    l0 = 10 ** (lo_fine / 20) * np.exp(1j * np.radians(ph))
    t = np.abs(l0 * tpl.relative()[:, 0] / (1 + l0 * tpl.relative()[:, 0]))
    spec = problem.specs[1]
    delta = spec.upper_mag(1e-3) / spec.lower_mag(1e-3)
    assert t.max() / t.min() <= delta * (1 + 1e-12)


def test_fine_factors_respect_the_budget(monkeypatch):
    qb = importlib.import_module("qftsynth.qft.bounds")

    # a template 0.05° wide: ⌈6 nodes across · 1° / 0.05°⌉ = 120; 0.01° wide: 600,
    # capped
    rel = np.exp(1j * np.radians(np.linspace(0.0, 0.05, 50)))[:, None] * np.ones((1, 4))
    assert np.all(qb.fine_factors(rel, 360) == 120)
    tiny = np.exp(1j * np.radians(np.linspace(0.0, 0.01, 50)))[:, None]
    assert qb.fine_factors(tiny, 360)[0] == qb._FINE_MAX_FACTOR
    monkeypatch.setattr(qb, "_FINE_BUDGET", 50 * 360 * 100.0)
    r = qb.fine_factors(rel, 360)
    assert np.sum(r[r > 1]) * 360 * 50 <= 50 * 360 * 100.0
    wide = np.exp(1j * np.radians(np.linspace(0.0, 5.0, 50)))[:, None]
    assert qb.fine_factors(wide, 360)[0] == 1

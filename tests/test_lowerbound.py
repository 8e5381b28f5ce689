"""The proven lower bound on khf (synthesis/lowerbound.py, CONTRACT §10).

Oracles: a dense scan of 1-2 root coordinates with the global stage's exact
lowest feasible stabilizing gain per root set (``lowest_gain`` on the bounds of
the same plants and frequencies, read conservatively between phase nodes), and
direct evaluation of the enclosures, tables and unions on samples. Reference
designs: benchmarks/corpus/reference.json (the long reference search, certified
by qftsynth.verify) and the corpus files' hand designs.
"""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pytest

import qftsynth as qs
from qftsynth.analysis.check import verification_samples
from qftsynth.qft.bounds import bounds as compute_bounds
from qftsynth.qft.templates import templates as compute_templates
from qftsynth.synthesis.globalstage import lowest_gain
from qftsynth.synthesis.lowerbound import (
    LowerBoundOptions,
    bound_frequencies,
    cell_tables,
    counted_specs,
    khf_lower_bound,
)
from qftsynth.synthesis.rootbox import enclosure, intersect_keep, union_keep
from qftsynth.synthesis.structure import stability_poly

ROOT = Path(__file__).resolve().parents[1]

SMALL = """
name = "lb-small"
[plant]
num = ["k"]
den = ["1", "a", "0"]
[plant.parameters]
k = { nominal = 2.0, min = 1.0, max = 4.0 }
a = { nominal = 2.0, min = 1.0, max = 3.0 }
[templates]
points = 4
[verification]
points = 5
random = 0
[frequencies]
design = [0.3, 1, 3, 10]
check = { min = 0.1, max = 100.0, points = 200 }
[[specs]]
type = "stability"
bound = 1.3
[[specs]]
type = "output_disturbance"
bound = { num = [1, 0], den = [1, 1] }
band = [0.0, 1.0]
[controller]
real_zeros = 1
real_poles = 1
root_range = [0.1, 100.0]
"""


def _small(**controller) -> qs.Problem:
    text = SMALL
    if controller:
        body = "\n".join(f"{k} = {v}" for k, v in controller.items())
        text = text.split("[controller]")[0] + "[controller]\n" + body + \
            "\nroot_range = [0.1, 100.0]\n"
    return qs.loads_spec(text)


def _scan_oracle(problem: qs.Problem, n: int) -> float:
    """min over a dense scan of the root coordinates of the exact lowest gain that
    meets the bounds of the verification plants at the lower bound's frequencies
    and stabilizes the nominal loop [dB]."""
    opts = LowerBoundOptions()
    omega = bound_frequencies(problem, opts.per_decade, counted_specs(problem)[0])
    values, _, _ = verification_samples(problem)
    tpl = compute_templates(problem, omega, values=values)
    bnd = compute_bounds(problem, tpl, n_phase=720, pairs="all")
    st = problem.controller
    plant = stability_poly(problem, problem.plant.nominal_values(), st)
    lo, hi = (math.log10(v) for v in problem.root_range)
    axes = [np.linspace(lo, hi, n)] * (st.real_zeros + st.real_poles)
    grid = np.stack(np.meshgrid(*axes, indexing="ij"), axis=-1).reshape(-1, len(axes))
    best = math.inf
    for sign in (1, -1):
        g = lowest_gain(st, sign, grid, bnd, plant)
        best = min(best, float(np.min(g)))
    return 20.0 * best


@pytest.mark.parametrize("structure", [{"integrators": 1, "real_zeros": 1},
                                       {"real_zeros": 1, "real_poles": 1}])
def test_bound_against_a_dense_scan(structure):
    problem = _small(**structure)
    got = khf_lower_bound(problem, options=LowerBoundOptions(seconds=6.0))
    scan = _scan_oracle(problem, 60 if len(structure) == 1 else 45)
    assert got.db is not None and math.isfinite(scan)
    # never above the exact optimum on the same constraints (the scan is above that)
    assert got.db <= scan + 1e-6
    # and close to it: the relaxation gives away little on such a problem
    assert got.db >= scan - 1.5
    # the relaxed optimum found is a root set the scan also judges: not below the bound
    assert got.relaxed_db is None or got.relaxed_db >= got.db - 1e-9


def test_union_keep_is_the_exact_union_or_less():
    rng = np.random.default_rng(3)
    lo = rng.uniform(0, 50, (200, 12))
    hi = lo + rng.exponential(2.0, lo.shape)
    lo[rng.random(lo.shape) < 0.2] = np.nan
    out = union_keep(lo, hi, 3)
    xs = np.linspace(-1, 70, 3001)
    for r in range(lo.shape[0]):
        ok = ~np.isnan(lo[r])
        covered = np.any((xs[:, None] > lo[r, ok]) & (xs[:, None] < hi[r, ok]), axis=1)
        p = out[r][~np.isnan(out[r, :, 0])]
        mine = np.any((xs[:, None] > p[:, 0]) & (xs[:, None] < p[:, 1]), axis=1)
        assert not np.any(mine & ~covered)  # forbids nothing the intervals do not
    full = union_keep(lo, hi, 12)
    a = intersect_keep(full[:5], full[5:10], 12)
    for r in range(5):
        for x in xs[::10]:
            ina = np.any((x > full[r, :, 0]) & (x < full[r, :, 1]))
            inb = np.any((x > full[r + 5, :, 0]) & (x < full[r + 5, :, 1]))
            inab = np.any((x > a[r, :, 0]) & (x < a[r, :, 1]))
            assert inab == (ina and inb)


def test_enclosure_holds_every_sample_of_the_box():
    st = qs.ControllerStructure(integrators=1, real_zeros=1, real_poles=1,
                                complex_zeros=1, complex_poles=1)
    rng = np.random.default_rng(0)
    omega = np.logspace(-2, 3, 40)
    lo = np.array([[-1.0, 0.5, 0.0, 0.05, 1.0, 0.0]])
    hi = np.array([[0.2, 1.5, 1.2, 1.4, 1.8, 0.9]])
    p_lo, p_hi, m_lo, m_hi = enclosure(st, omega, lo, hi)
    x = lo + (hi - lo) * rng.random((3000, 6))
    x[:8] = np.where(rng.random((8, 6)) < 0.5, lo, hi)  # corners too
    s = 1j * omega[None, :]
    a, b = 10 ** x[:, 0:1], 10 ** x[:, 1:2]
    wz, zz, wp, zp = 10 ** x[:, 2:3], x[:, 3:4], 10 ** x[:, 4:5], x[:, 5:6]
    g = (s + a) * (s * s + 2 * zz * wz * s + wz * wz) / (
        s * (s + b) * (s * s + 2 * zp * wp * s + wp * wp))
    mag = 20 * np.log10(np.abs(g))
    assert np.all(mag >= m_lo - 1e-9) and np.all(mag <= m_hi + 1e-9)
    mid = 0.5 * (p_lo + p_hi)
    ph = mid + np.angle(g * np.exp(-1j * mid))  # the branch nearest the middle
    assert np.all(ph >= p_lo - 1e-9) and np.all(ph <= p_hi + 1e-9)


def test_cell_tables_forbid_only_what_every_phase_of_the_cell_forbids():
    rng = np.random.default_rng(1)
    n = 30
    a = rng.uniform(-1, 2, n)
    b = rng.uniform(0, 3, n)
    th = rng.uniform(-np.pi, np.pi, n)
    c = rng.uniform(-1, 2, n)
    cells = 64
    table = cell_tables([(a, b, th, c)], cells, 6)
    for cell in range(0, cells, 5):
        psi = -2 * np.pi + 2 * np.pi * (cell + np.linspace(0, 1, 41)) / cells
        for lo_db, hi_db in table[cell]:
            if np.isnan(lo_db):
                continue
            for l_db in np.linspace(max(lo_db, -60), min(hi_db, 60), 9)[1:-1]:
                lv = 10 ** (l_db / 20)
                q = a[None, :] * lv * lv + 2 * b[None, :] * np.cos(psi[:, None] + th) * lv + c
                assert np.all(np.any(q < 0, axis=1))  # forbidden at every phase


def test_forbidden_gains_against_a_scan_of_gains():
    """CellTables.forbidden_gains (the two sparse-table entries' pairwise pieces,
    float32 rounded inwards) against the obvious check on the float64 cell tables: a
    gain is forbidden when the rectangle it puts L0 in lies inside one interval of
    the table of every cell its phase range meets. Every gain called forbidden is
    (a proof may forbid less, never more), and the scan's forbidden gains are found
    but for the float32 rounding."""
    from qftsynth.synthesis.lowertables import CellTables

    rng = np.random.default_rng(7)
    n_cells, keep, n_freq = 64, 4, 3
    cells = np.stack([cell_tables([(rng.uniform(-1, 2, 25), rng.uniform(0, 3, 25),
                                    rng.uniform(-np.pi, np.pi, 25),
                                    rng.uniform(-1, 2, 25))], n_cells, keep)
                      for _ in range(n_freq)])
    tab = CellTables(cells, keep)
    b = 60
    p_lo = rng.uniform(-8.0, 8.0, (b, n_freq))
    p_hi = p_lo + rng.choice([0.0, 0.01, 0.2, 1.0, 7.0], (b, n_freq))
    m_lo = rng.uniform(-10.0, 10.0, (b, n_freq))
    m_hi = m_lo + rng.choice([0.0, 0.5, 3.0], (b, n_freq))
    g_lo, g_hi = tab.forbidden_gains(p_lo, p_hi, m_lo, m_hi)
    step = 2 * np.pi / n_cells
    gains = np.linspace(-60.0, 60.0, 1201)

    def scan(r, margin):
        """Gains forbidden at some frequency, each rectangle kept ``margin`` dB
        inside the cells' intervals."""
        out = np.zeros(gains.size, dtype=bool)
        for f in range(n_freq):
            first = int(np.floor(p_lo[r, f] / step))
            last = min(int(np.floor(p_hi[r, f] / step)), first + n_cells - 1)
            inside = np.ones(gains.size, dtype=bool)
            for c in np.arange(first, last + 1) % n_cells:
                lo_db, hi_db = cells[f, c, :, 0], cells[f, c, :, 1]
                ok = ~np.isnan(lo_db)
                inside &= np.any((gains[:, None] + m_lo[r, f] >= lo_db[ok] + margin) &
                                 (gains[:, None] + m_hi[r, f] <= hi_db[ok] - margin),
                                 axis=1)
            out |= inside
        return out

    for r in range(b):
        mine = np.any((gains[:, None] > g_lo[r]) & (gains[:, None] < g_hi[r]), axis=1)
        assert not np.any(mine & ~scan(r, 0.0)), r    # never more than the scan
        assert not np.any(scan(r, 1e-3) & ~mine), r   # and all it finds, off the edges


def _reference(stem: str, folder: str = "corpus") -> float:
    ref = json.loads((ROOT / "benchmarks" / folder / "reference.json").read_text())
    entry = ref["problems"][stem]
    assert entry["certified"]
    return float(entry["khf_db"])


@pytest.mark.parametrize("stem, folder, seconds", [
    ("toolbox_ex1_proper", "corpus", 10.0), ("toolbox_ex9_flexible", "corpus", 10.0),
    ("dycops_dcmotor_fourth_order", "corpus", 6.0),
    ("nataraj_tharewal_desalination", "corpus", 6.0),
    # a tracking problem whose first plant choice misses the worst pairs (plant cuts),
    # and a double integrator (the stability gap tested at the specs' gain)
    ("horowitz_sidi_dcmotor", "corpus", 8.0), ("satellite_attitude", "unseen", 8.0)])
def test_bound_never_above_a_reference_design(stem, folder, seconds):
    """The bound at or below the certified reference design of the structure and box
    (benchmarks/<folder>/reference.json: differential evolution, corpus_reference.py)
    and every certified hand design of the file in the box."""
    problem = qs.load_spec(ROOT / "benchmarks" / folder / f"{stem}.toml")
    # (the tables of 4,000 plants at some 50 frequencies take most of the time)
    got = khf_lower_bound(problem, options=LowerBoundOptions(seconds=seconds, per_decade=4))
    assert got.db is not None
    assert got.db <= _reference(stem, folder)
    for hand in problem.hand_designs:  # hand designs of the same structure and box
        v = qs.synthesis.parametrization.Parametrization.vector_of(problem.controller,
                                                                  hand.controller)
        if v is None:
            continue
        mags = np.abs(np.concatenate([hand.controller.zeros, hand.controller.poles]))
        mags = mags[mags > 1e-12]
        lo, hi = problem.root_range
        if np.all((mags >= lo) & (mags <= hi)) and \
                qs.verify(problem, qs.Design(hand.controller, hand.prefilter),
                          time_domain=False, box_search=False).certified:
            assert got.db <= 20 * math.log10(abs(hand.controller.gain))


def test_synthesis_reports_the_bound(tmp_path):
    problem = _small()
    result = qs.run_synthesis(problem, options=qs.SynthOptions(n_jobs=1, time_limit=60,
                                                               lower_bound=4.0))
    extra = result.design.extra
    assert isinstance(extra["khf_lower_bound_db"], float)
    details = extra["khf_lower_bound"]
    assert {"boxes_explored", "seconds", "finished"} <= set(details)
    if result.certified:
        assert extra["khf_lower_bound_db"] <= result.design.khf_db + 1e-9
    result.design.save(tmp_path / "design.json", result.report)
    data = json.loads((tmp_path / "design.json").read_text())
    assert data["khf_lower_bound_db"] == extra["khf_lower_bound_db"]
    from qftsynth.io.report import write_synthesis_report

    write_synthesis_report(tmp_path, problem, result)
    text = (tmp_path / "report.md").read_text()
    assert "has khf below" in text and "(proved)" in text and "dB above" in text


def test_cli_lower_bound_zero_gives_null(tmp_path):
    from qftsynth.cli import main

    spec = tmp_path / "small.toml"
    spec.write_text(SMALL)
    out = tmp_path / "out"
    main(["synth", str(spec), "--out", str(out), "--jobs", "1", "--lower-bound", "0"])
    data = json.loads((out / "design.json").read_text())
    assert data["khf_lower_bound_db"] is None
    assert data["khf_lower_bound"]["finished"] is False
    assert main(["synth", str(spec), "--lower-bound", "-1"]) == 2


def test_nothing_forbidden_gives_the_floor():
    """A batch whose boxes no constraint forbids any gain of (the forbidden-gain
    columns all dropped, as on nataraj_kubal_acc90, where arbitrarily small loop
    gains meet the specs) gets the floor, not an error."""
    from qftsynth.synthesis.lowerbound import _FLOOR_DB, _lowest_allowed

    got = _lowest_allowed(np.zeros((3, 0)), np.zeros((3, 0)))
    assert np.all(got == _FLOOR_DB)
    got = _lowest_allowed(np.array([[_FLOOR_DB - 1.0, np.nan]]), np.array([[5.0, np.nan]]))
    assert got[0] == 5.0


def test_sampled_data_problems_get_null():
    problem = qs.load_spec(ROOT / "benchmarks/corpus/toolbox_ex12_digital_T10ms.toml")
    got = khf_lower_bound(problem, options=LowerBoundOptions(seconds=1.0))
    assert got.db is None and "sampled" in got.note


def test_stability_over_a_box_on_a_plant_with_poles_on_the_axis():
    """lowerstability.NominalStability on k/(s² + a) (poles at ±j20.7, the marginal
    maglev of benchmarks/corpus/purohit_maglev_marginal.toml, nominal values) with a
    filtered PID: every gain it calls unstable has a closed-loop pole in the right
    half plane (numpy.roots of the characteristic polynomial, the oracle), and the
    loop that gave the old bound of -103 dB (6.99e-6·(s + 2957)²/(s(s + 29.2)),
    every plant unstable) is called unstable: near an axis pole the cells get finer,
    so a cell's magnitude range no longer holds every gain."""
    from qftsynth.model.problem import ControllerStructure
    from qftsynth.synthesis.lowerstability import NominalStability

    structure = ControllerStructure(integrators=1, real_zeros=2, real_poles=1)
    k, a = 877.5, 430.25
    stab = NominalStability(structure, (np.array([k]), np.array([1.0, 0.0, a]), 0),
                            (1e-3, 3e3), (0.0, 1.5))
    rng = np.random.default_rng(3)
    x = np.column_stack([rng.uniform(-1, 3.4, 40), rng.uniform(-1, 3.4, 40),
                         rng.uniform(-1, 3.4, 40)])
    x = np.vstack([x, [[3.4708, 3.4708, 1.4657]]])
    sign = np.ones(x.shape[0])
    forb = stab.forbidden(sign, x, x)
    for i in range(x.shape[0]):
        num = np.poly(-(10.0 ** x[i, :2])).real
        den = np.polymul([1.0, 0.0], [1.0, 10.0 ** x[i, 2]])
        for lo_db, hi_db in forb[i]:
            if np.isnan(lo_db):
                continue
            for g_db in np.linspace(max(lo_db, -200.0), min(hi_db, 200.0), 7)[1:-1]:
                char = np.polyadd(np.polymul(den, [1.0, 0.0, a]),
                                  10.0 ** (g_db / 20.0) * k * num)
                assert np.roots(char).real.max() > 0, (x[i], g_db)
    last = forb[-1]
    assert np.any((last[:, 0] < -103.0) & (last[:, 1] > -103.0))


@pytest.mark.parametrize("ref", [None, 0.3, 40.0])
def test_stability_verdicts_hold_over_the_whole_box(ref):
    """What a sub-box inherits (lowerbound._box_bounds): every gain of a gap that
    NominalStability.gaps calls unstable for a box gives a right-half-plane
    closed-loop root (numpy.roots, the oracle) at root sets sampled all over the
    box, its corners too, not only at the centre the test ran at; and a gap called
    stable at a box holds no such root set and gain either. The plant of
    test_stability_over_a_box_on_a_plant_with_poles_on_the_axis. With ``ref`` the
    gaps are of λ = khf·|G(jω_r)|/khf (relative_box_bounds): each sampled root set's
    khf is λ less its own |G(jω_r)|/khf."""
    from qftsynth.model.problem import ControllerStructure
    from qftsynth.synthesis.lowerstability import NominalStability

    structure = ControllerStructure(integrators=1, real_zeros=2, real_poles=1)
    k, a = 877.5, 430.25
    stab = NominalStability(structure, (np.array([k]), np.array([1.0, 0.0, a]), 0),
                            (1e-3, 3e3), (0.0, 1.5))
    rng = np.random.default_rng(5)
    centre = rng.uniform(-1, 3.2, (30, 3))
    lo, hi = centre - 0.15, centre + 0.15
    unstable, stable = stab.gaps(np.ones(30), lo, hi, ref=ref)
    checked = 0
    for i in range(30):
        x = lo[i] + (hi[i] - lo[i]) * rng.random((12, 3))
        x[:2] = [lo[i], hi[i]]
        shift = np.zeros(12) if ref is None else \
            enclosure(structure, np.array([ref]), x, x)[2][:, 0]
        for gaps, want in ((unstable[i], True), (stable[i], False)):
            for g_lo, g_hi in gaps:
                if np.isnan(g_lo):
                    continue
                for g_db in np.linspace(max(g_lo, -200.0), min(g_hi, 200.0), 5)[1:-1]:
                    for row, m_r in zip(x, shift, strict=True):
                        k_db = g_db - m_r
                        num = np.poly(-(10.0 ** row[:2])).real
                        den = np.polymul([1.0, 0.0], [1.0, 10.0 ** row[2]])
                        char = np.polyadd(np.polymul(den, [1.0, 0.0, a]),
                                          10.0 ** (k_db / 20.0) * k * num)
                        worst = np.roots(char).real.max()
                        # (a stable gap: no root clearly right of the axis)
                        assert (worst > 0) if want else (worst < 1e-6 * np.abs(
                            np.roots(char)).max()), (i, row, k_db)
                        checked += 1
    assert checked > 100


def test_plant_choices_and_frequency_order():
    """lowertables.boundary_subset keeps the convex hull's vertices and at most m
    points; coarse_to_fine is a permutation whose prefixes spread (the ends first)."""
    from qftsynth.qft.raysearch import hull_vertices
    from qftsynth.synthesis.lowertables import boundary_subset, coarse_to_fine

    rng = np.random.default_rng(0)
    pts = np.exp(rng.uniform(-1, 1, 3000) + 1j * rng.uniform(-2, -1, 3000))
    got = boundary_subset(pts, 200)
    assert got.size <= 200 and np.unique(got).size == got.size
    xy = np.column_stack([np.angle(pts), np.log(np.abs(pts))])
    assert set(hull_vertices(xy).tolist()) <= set(got.tolist())
    order = coarse_to_fine(37)
    assert sorted(order.tolist()) == list(range(37)) and order[:2].tolist() == [0, 36]
    assert np.max(np.diff(np.sort(order[:9]))) <= 9


def test_relative_magnitude_holds_every_sample_of_the_box():
    """rootbox.relative_magnitude and relative_dc: |G(jω)/G(jω_r)| and G's DC
    asymptote over |G(jω_r)|, evaluated directly from the complex factors at root
    sets sampled all over the box (its corners too) and over frequency intervals,
    lie in the ranges; and below ω_r a root far above the frequencies (which shifts
    every |G(jω)| alike) leaves the relative range narrower than the absolute one."""
    from qftsynth.synthesis.rootbox import relative_dc, relative_magnitude

    st = qs.ControllerStructure(integrators=1, real_zeros=1, real_poles=1,
                                complex_zeros=1, complex_poles=1)
    rng = np.random.default_rng(2)
    w0 = np.logspace(-2, 3, 30)
    w1 = w0 * 1.2
    lo = np.array([[-1.0, 2.5, 0.0, 0.05, 1.0, 0.1]])
    hi = np.array([[0.2, 3.5, 1.2, 1.4, 1.8, 0.9]])
    ref = 2.0
    d_lo, d_hi = relative_magnitude(st, w0, lo, hi, ref, w1)
    c_lo, c_hi = relative_dc(st, lo, hi, ref)
    x = lo + (hi - lo) * rng.random((3000, 6))
    x[:8] = np.where(rng.random((8, 6)) < 0.5, lo, hi)

    def g(s):
        a, b = 10 ** x[:, 0:1], 10 ** x[:, 1:2]
        wz, zz, wp, zp = 10 ** x[:, 2:3], x[:, 3:4], 10 ** x[:, 4:5], x[:, 5:6]
        return (s + a) * (s * s + 2 * zz * wz * s + wz * wz) / (
            s * (s + b) * (s * s + 2 * zp * wp * s + wp * wp))

    at_ref = 20 * np.log10(np.abs(g(np.array([[1j * ref]]))))
    for t in (0.0, 0.37, 1.0):   # points of each frequency interval
        w = w0 * (w1 / w0) ** t
        rel = 20 * np.log10(np.abs(g(1j * w[None, :]))) - at_ref
        assert np.all(rel >= d_lo - 1e-9) and np.all(rel <= d_hi + 1e-9)
    # at single frequencies the pairs' ranges are exact (their critical points)
    p_lo, p_hi = relative_magnitude(st, w0, lo, hi, ref)
    rel = 20 * np.log10(np.abs(g(1j * w0[None, :]))) - at_ref
    assert np.all(rel >= p_lo - 1e-9) and np.all(rel <= p_hi + 1e-9)
    assert np.all(p_lo >= d_lo - 1e-9) and np.all(p_hi <= d_hi + 1e-9)
    dc = 20 * (x[:, 0] - x[:, 1]) + 40 * (x[:, 2] - x[:, 4])   # ∏a·ωz² / (∏b·ωp²)
    rel_dc = dc - at_ref[:, 0]   # (integrator as 1/ω) over |G(jω_r)|
    assert np.all(rel_dc >= c_lo - 1e-9) and np.all(rel_dc <= c_hi + 1e-9)
    _, _, m_lo, m_hi = enclosure(st, w0[:5], lo, hi, w1[:5])
    assert np.all((d_hi - d_lo)[0, :5] < (m_hi - m_lo)[0, :5] - 10.0)  # 20 dB of b cancel


@pytest.mark.parametrize("stem", ["toolbox_ex2_tracking", "horowitz_sidi_dcmotor"])
def test_relative_box_bound_never_above_its_root_sets(stem):
    """lowerbound.relative_box_bounds over random boxes of the corpus problem's root
    box (widths 1 to 30 % of it) is at or below the least bound of 150 root sets
    sampled in the box, each bounded as a point (lo = hi, the constraints and
    nominal stability of the same tables): what a box's bound must be. On ex2's
    boxes it proves more than the bound per frequency somewhere (it is there to)."""
    from qftsynth.synthesis import lowerbound as lb
    from qftsynth.synthesis.lowerbound import relative_box_bounds
    from qftsynth.synthesis.structure import controller_signs

    problem = qs.load_spec(ROOT / "benchmarks" / "corpus" / f"{stem}.toml")
    opts = lb.LowerBoundOptions(seconds=10)
    st = problem.controller
    signs, _ = controller_signs(problem, st)
    builder = lb._builder(problem, opts)
    omega = lb.bound_frequencies(problem, opts.per_decade, builder.specs)
    cons = lb._Constraints(builder, st, lb._stability(problem, st, problem.root_range,
                                                      opts.zeta), omega, math.inf)
    lo0, hi0 = lb._root_box(st, problem.root_range, opts.zeta)
    w = np.unique(cons.omega)
    rng = np.random.default_rng(3)
    tighter = 0
    for _ in range(25):
        width = (hi0 - lo0) * rng.choice([0.01, 0.03, 0.1, 0.3])
        c = lo0 + rng.random(lo0.size) * (hi0 - lo0 - width)
        lo, hi = c[None], (c + width)[None]
        s = np.array([float(rng.choice(signs))])
        pts = lo + rng.random((150, lo.size)) * (hi - lo)
        least = cons(np.full(150, s[0]), pts, pts).min()
        per_frequency = lb.box_bounds(
            cons.tables, st, cons.omega, cons.p0, s, lo, hi, cons.stability)[0]
        for ref in np.geomspace(w[0], w[-1], 4):
            got = relative_box_bounds(cons.tables, st, cons.omega, cons.p0, s, lo, hi,
                                      cons.stability, float(ref))[0]
            assert got <= least + 1e-6, (lo, hi, ref, got, least)
            tighter += got > per_frequency + 0.01
    if stem == "toolbox_ex2_tracking":
        assert tighter > 0


def test_pair_relative_magnitude_over_frequency_intervals():
    """A complex pair's |(jω)² + 2ζωn·jω + ωn²| relative to the same at ω_r over a box
    of (log10 ωn, ζ) and frequency intervals (some holding ω_r), the stability cells'
    case of rootbox.relative_magnitude: 4,000 sampled (ωn, ζ, ω) per random box, the
    complex factor evaluated directly, all inside the range."""
    from qftsynth.synthesis.rootbox import _pair_relative_over

    rng = np.random.default_rng(4)
    for trial in range(100):
        wr = np.array([[10 ** rng.uniform(-1, 2)]])
        w0 = 10 ** rng.uniform(-2, 3, (1, 6))
        w1 = w0 * 10 ** rng.uniform(0, 0.3, (1, 6))
        if trial % 3 == 0:   # an interval around ω_r
            w0[0, 0], w1[0, 0] = 0.8 * wr[0, 0], 1.3 * wr[0, 0]
        lo = np.array([[rng.uniform(-1.5, 2.5), rng.uniform(0.1, 1.4)]])
        hi = lo + np.array([[rng.uniform(0, 0.6), rng.uniform(0, 0.5)]])
        hi[0, 1] = min(hi[0, 1], 1.5)
        d_lo, d_hi = _pair_relative_over(w0, w1, wr, lo, hi)
        x = lo + rng.random((4000, 2)) * (hi - lo)
        wn, z = 10 ** x[:, :1], x[:, 1:]
        w = w0 * (w1 / w0) ** rng.random((4000, 6))

        def mag(w, wn=wn, z=z):
            return 20 * np.log10(np.abs(-w * w + 2j * z * wn * w + wn * wn))

        rel = mag(w) - mag(wr)
        assert np.all(rel >= d_lo - 1e-7) and np.all(rel <= d_hi + 1e-7), trial

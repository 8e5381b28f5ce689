"""A proven lower bound on khf for the spec's controller structure and root box.

Every certified design meets each counted spec, within the verification
tolerance, at every frequency of the check grid for every plant of the
verification set (CONTRACT §2). With the controller's roots in a box B of
root coordinates (log10 root magnitudes, log10 ωn and ζ of complex pairs),
the loop L0(jω) = khf·R(jω) has R = P0·G/khf, which depends on the roots only;
at each chosen check frequency, R(jω) lies in a Nichols rectangle (an
interval of phase and one of magnitude) computed exactly from the
monotonicity of every factor in its own coordinates (:func:`enclosure`).

For one plant (or one ordered plant pair of the tracking spread) each spec is
a quadratic inequality a·l² + 2·B·cos(ψ + θ)·l + c ≥ 0 in l = |L0| at the
loop phase ψ (:mod:`qftsynth.qft.quadratic`). Over a phase cell
[ψ0, ψ1] the magnitudes forbidden at *every* phase of the cell are those of
the same quadratic with cos(ψ + θ) replaced by its largest value on the cell;
their union over the plants is a cell table, a subset of the forbidden set at
each phase of the cell (:func:`cell_tables`). Over a range of cells the
intersection of their tables is read from a sparse table of intersections
(:class:`CellTables`). A gain is then surely forbidden for the whole box at
ω when the rectangle it puts L0 in lies inside one forbidden interval of
every cell the phase interval meets; the lowest gain not surely forbidden at
any frequency nor surely nominally unstable (:mod:`.lowerstability`) is the
box's bound (:func:`box_bounds`); the same with the gain taken at a reference
frequency (:func:`relative_box_bounds`: one root moves the loop at every
frequency together, which the rectangles per frequency forget) gives a second,
and the box keeps the larger. Branch and bound over the boxes (best
first, the coordinate that moves the loop most split, boxes above the
incumbent design pruned; the check frequencies and plants where the best
root set found breaks a spec join the constraints during the search) gives
a global bound, the least over the boxes still open, valid whenever the
search stops.

What it drops, which only lowers the bound: family stability (nominal
stability is kept, through crossing gains and one root test per gap of
gains; the controller sign that :func:`controller_signs` allows), every frequency and
plant not chosen, step-response targets and the tracking band derived from
them (a means of the tool, not the user's spec), the margins specs (their
check is on the crossings, not a per-frequency region), the prefilter
(tracking enters as the spread max|T_i|/min|T_i| <= upper/lower, what any
prefilter needs). Each spec limit is loosened by the verification tolerance.

Takes: Problem, the root box, optionally the certified khf of a design.
Returns: :class:`KhfLowerBound`.

References
----------
Chait, Y., Yaniv, O. (1993). Multi-input/single-output computer-aided control
design using the quantitative feedback theory. Int. J. Robust Nonlinear
Control 3(1), 47-54 (the quadratic inequalities).
Nataraj, P. S. V., Deshpande, S. G. (2007). Interval analysis based synthesis
of QFT controllers. (Interval branch and bound for the design-frequency
problem, real roots.)
Moore, R. E., Kearfott, R. B., Cloud, M. J. (2009). Introduction to Interval
Analysis. SIAM.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, field

import numpy as np

from ..lti.nyquist import NyquistPlant
from ..model.problem import ControllerStructure, Problem
from .fixed import absorb_fixed
from .lowerstability import NominalStability
from .lowertables import (
    CellTables,
    TableBuilder,
    bound_frequencies,
    cell_tables,
    counted_specs,
)
from .parametrization import Parametrization
from .rootbox import enclosure, factor_widths, phase_enclosure, relative_magnitude, union_keep
from .structure import controller_signs, stability_poly

__all__ = ["LowerBoundOptions", "KhfLowerBound", "CellTables", "khf_lower_bound",
           "relative_box_bounds",
           "design_lower_bound", "lower_bound_entries",
           "constraint_tables", "cell_tables", "box_bounds", "counted_specs",
           "bound_frequencies", "LOWER_BOUND_SECONDS"]

# the default time of the lower bound after a synthesis [s] (qftsynth synth --lower-bound)
LOWER_BOUND_SECONDS = 20.0

_FLOOR_DB = -1.0e6   # the bound's start: below any khf a design can have


@dataclass(frozen=True)
class LowerBoundOptions:
    """Settings of the lower bound.

    seconds : wall time of the whole computation (tables and search) [s].
    per_decade : check-grid frequencies per decade used (log-spaced targets, each
        replaced by the nearest check frequency), besides the spec's design ones.
    n_cells : phase cells over 360°.
    k_keep : forbidden intervals kept per cell table (dropping one only relaxes).
    max_plants : per frequency at most this many template boundary points enter the
        per-plant quadratics.
    pair_plants : the tracking pairs (i, k): i among this many boundary points, k among
        this many vertices of the inverse template's convex hull (the farthest point
        from any −L0 is one: min|T|).
    batch : boxes split per step (their children are evaluated in one call).
    tol_db : the search stops when the bound is this close to the best point found.
    refs : reference frequencies of :func:`relative_box_bounds`, spread evenly in
        log10 ω inside the frequencies used (0: the bound per frequency alone).
    min_width : boxes narrower than this in every coordinate [decades, ζ] are not split.
    zeta : ζ range of complex pairs: the synthesizer's (loopshape's (0.1, 1.5)), part of
        the box it searches (a range reaching ζ = 0 holds controllers with poles on
        the axis, whose resonance between check frequencies no box can rule out).
    incumbent_db : khf of a certified design of the structure [dB]: boxes whose bound
        passes it are pruned (the bound stays valid; it only saves time).
    """

    seconds: float = LOWER_BOUND_SECONDS
    per_decade: float = 8.0
    n_cells: int = 1024
    k_keep: int = 4
    max_plants: int = 120
    pair_plants: int = 28
    batch: int = 256
    tol_db: float = 0.01
    refs: int = 2
    min_width: float = 1e-5
    zeta: tuple[float, float] = (0.1, 1.5)
    incumbent_db: float | None = None


@dataclass(frozen=True)
class KhfLowerBound:
    """The proven lower bound and how it was found.

    db : no controller of the structure with its roots in ``root_range`` (ζ of
        complex pairs in ``zeta``) has 20·log10 khf below this [dB]; None when not
        computed (``note`` says why) or when the specs do not bound khf from below.
    boxes : boxes evaluated; seconds : wall time; finished : the search closed (the
        bound is within ``tol_db`` of the best point of its relaxation, or every box
        was pruned or is at the resolution): a longer run would not raise it.
    relaxed_db : the lowest khf of a root set found that meets every constraint the
        bound uses (an upper bound on what the bound can reach; a gap between it and
        a design is the search's or the relaxation's, not the bound's).
    """

    db: float | None
    boxes: int = 0
    seconds: float = 0.0
    finished: bool = False
    relaxed_db: float | None = None
    relaxed_point: dict | None = None
    root_range: tuple[float, float] | None = None
    zeta: tuple[float, float] | None = None
    n_frequencies: int = 0
    n_plants: int = 0
    signs: tuple[int, ...] = ()
    note: str = ""
    table_seconds: float = 0.0
    extra: dict = field(default_factory=dict)

    def to_dict(self) -> dict:
        """design.json's ``khf_lower_bound`` details (CONTRACT §10)."""
        out = {"boxes_explored": self.boxes, "seconds": round(self.seconds, 3),
               "finished": self.finished,
               "root_range": list(self.root_range) if self.root_range else None,
               "zeta": list(self.zeta) if self.zeta else None,
               "frequencies": self.n_frequencies, "plants": self.n_plants,
               "signs": list(self.signs), "relaxed_optimum_db": self.relaxed_db,
               "relaxed_optimum": self.relaxed_point, "table_seconds":
               round(self.table_seconds, 3)}
        if self.note:
            out["note"] = self.note
        out.update(self.extra)
        return out

    def sentence(self, khf_db: float | None) -> str:
        """report.md's line."""
        if self.db is None:
            return f"lower bound on khf: not computed ({self.note or 'no bound'})"
        lo, hi = self.root_range or (math.nan, math.nan)
        text = f"no controller of this structure in the box has khf below {self.db:.2f} dB (proved)"
        if khf_db is not None and math.isfinite(khf_db):
            text += f"; this design is {khf_db - self.db:.2f} dB above"
        how = "finished" if self.finished else "stopped at the time limit"
        text += f" (roots in [{lo:.4g}, {hi:.4g}] rad/s"
        return text + f"; {self.boxes} boxes, {self.seconds:.1f} s, {how})"


# ---------------------------------------------------------------------------
# the constraints: cell tables of surely forbidden |L0| per frequency
# ---------------------------------------------------------------------------


# ---------------------------------------------------------------------------
# the loop over a box of roots
# ---------------------------------------------------------------------------

def box_bounds(tables: CellTables, structure: ControllerStructure, omega: np.ndarray,
               p0: np.ndarray, signs: np.ndarray, lo: np.ndarray, hi: np.ndarray,
               stability: NominalStability | None = None) -> np.ndarray:
    """Per box (rows of lo, hi with its sign), the lowest khf [dB] not surely
    forbidden at some frequency nor by the nominal closed loop's stability
    (+inf: every gain is; ``_FLOOR_DB``: no bound)."""
    return _box_bounds(tables, structure, omega, p0, signs, lo, hi, stability)[0]


_KEEP_UNSTABLE = 8   # unstable gain intervals a box carries to its sub-boxes


def _box_bounds(tables, structure, omega, p0, signs, lo, hi, stability, inherited=None):
    """:func:`box_bounds`, and the stability verdicts the boxes hand down:
    (bound (B,), unstable (B, n_u, 2), no-pole-found gaps (B, n_s, 2)) [dB].

    inherited : (unstable, stable) of the box each row was split from, or None. The
    parent's unstable gains are unstable for every root set of the row (it holds
    fewer); where the least gain they and the specs leave lies in a gap the parent
    tested without finding an unstable pole, a test of the row would find the same
    (its gap holds the parent's), so it is skipped: only the rows whose least gain
    lies in none of the parent's gaps are tested afresh."""
    p_lo, p_hi, m_lo, m_hi = enclosure(structure, omega, lo, hi)
    shift = np.angle(p0)[None, :] + np.where(signs < 0, np.pi, 0.0)[:, None]
    with np.errstate(divide="ignore"):
        gain0 = 20.0 * np.log10(np.abs(p0))[None, :]
    g_lo, g_hi = tables.forbidden_gains(p_lo + shift, p_hi + shift, m_lo + gain0,
                                        m_hi + gain0)
    n_b = lo.shape[0]
    if stability is None:
        empty = np.zeros((n_b, 0, 2))
        return _lowest_allowed(g_lo, g_hi), empty, empty
    if inherited is None:
        u_in, s_in = np.zeros((n_b, 0, 2)), np.zeros((n_b, 0, 2))
    else:
        u_in, s_in = inherited
    g = _lowest_allowed(np.concatenate([g_lo, u_in[..., 0]], axis=1),
                        np.concatenate([g_hi, u_in[..., 1]], axis=1))
    with np.errstate(invalid="ignore"):
        known = np.any((s_in[..., 0] < g[:, None]) & (g[:, None] < s_in[..., 1]), axis=1)
    test = np.flatnonzero(~known & np.isfinite(g))
    u_out, s_out = u_in, s_in
    if test.size:
        u_new, s_new = stability.gaps(signs[test], lo[test], hi[test], hint=g[test])
        width = max(s_in.shape[1], s_new.shape[1])
        s_out = np.full((n_b, width, 2), np.nan)
        s_out[:, :s_in.shape[1]] = s_in
        s_out[test] = np.nan
        s_out[test, :s_new.shape[1]] = s_new
        both = np.full((n_b, u_in.shape[1] + u_new.shape[1], 2), np.nan)
        both[:, :u_in.shape[1]] = u_in
        both[test, u_in.shape[1]:] = u_new
        g = g.copy()
        g[test] = _lowest_allowed(np.concatenate([g_lo[test], both[test, :, 0]], axis=1),
                                  np.concatenate([g_hi[test], both[test, :, 1]], axis=1))
        u_out = union_keep(both[..., 0], both[..., 1], _KEEP_UNSTABLE)
    return g, u_out, s_out


def relative_box_bounds(tables: CellTables, structure: ControllerStructure, omega: np.ndarray,
                        p0: np.ndarray, signs: np.ndarray, lo: np.ndarray, hi: np.ndarray,
                        stability: NominalStability | None, ref: float,
                        phase: tuple[np.ndarray, np.ndarray] | None = None) -> np.ndarray:
    """:func:`box_bounds` with the loop's gain taken at ω_r = ``ref``: λ = |L0(jω_r)|
    [dB]. At each frequency |L0(jω)| = λ + |G(jω)/G(jω_r)| + |P0(jω)|, whose range
    over the box (:func:`.rootbox.relative_magnitude`) is narrow near ω_r even where
    the roots move every |G(jω)| together; the least λ not surely forbidden (specs and
    nominal stability, both in λ) less the largest |G(jω_r)|/khf over the box is a
    bound on khf. Where specs at different frequencies conflict only for the root
    sets of the box together, it proves what the bound per frequency cannot.

    phase : the boxes' phase ranges at ``omega`` when already computed."""
    if phase is None:
        p_lo, p_hi, d_lo, d_hi = enclosure(structure, omega, lo, hi, ref=ref)
    else:
        (p_lo, p_hi), (d_lo, d_hi) = phase, relative_magnitude(structure, omega, lo, hi, ref)
    _, _, r_lo, r_hi = enclosure(structure, np.array([float(ref)]), lo, hi)
    shift = np.angle(p0)[None, :] + np.where(signs < 0, np.pi, 0.0)[:, None]
    with np.errstate(divide="ignore"):
        gain0 = 20.0 * np.log10(np.abs(p0))[None, :]
    g_lo, g_hi = tables.forbidden_gains(p_lo + shift, p_hi + shift, d_lo + gain0,
                                        d_hi + gain0)
    lam = _lowest_allowed(g_lo, g_hi)
    if stability is not None:
        test = np.isfinite(lam)
        if test.any():
            u, _ = stability.gaps(signs[test], lo[test], hi[test], hint=lam[test], ref=ref)
            lam[test] = _lowest_allowed(np.concatenate([g_lo[test], u[..., 0]], axis=1),
                                        np.concatenate([g_hi[test], u[..., 1]], axis=1))
    return lam - r_hi[:, 0]


def _lowest_allowed(g_lo: np.ndarray, g_hi: np.ndarray) -> np.ndarray:
    """The least gain >= the floor inside none of the open intervals (g_lo, g_hi) of
    its row (NaN: none): jump past every interval holding it until none does."""
    g = np.full(g_lo.shape[0], _FLOOR_DB)
    if g_lo.shape[1] == 0:  # nothing forbidden
        return g
    with np.errstate(invalid="ignore"):
        for _ in range(g_lo.shape[1] + 1):
            inside = (g_lo < g[:, None]) & (g[:, None] < g_hi)
            new = np.where(inside, g_hi, -np.inf).max(axis=1)
            up = new > g
            if not up.any():
                break
            g = np.where(up, new, g)
    return g


# ---------------------------------------------------------------------------
# branch and bound


def _root_box(structure: ControllerStructure, root_range: tuple[float, float],
              zeta: tuple[float, float]) -> tuple[np.ndarray, np.ndarray]:
    lo, hi = Parametrization(structure, 1).bounds(root_range[0], root_range[1], zeta)
    return lo[1:], hi[1:]


def _order_groups(structure: ControllerStructure) -> list[tuple[int, int]]:
    """Pairs of coordinates (k, k') of interchangeable roots kept ordered (x_k <= x_k'):
    real roots of one kind, and complex pairs of one kind by log10 ωn."""
    sl = Parametrization(structure, 1).slices()
    out = []
    for name, step in (("rz", 1), ("rp", 1), ("cz", 2), ("cp", 2)):
        idx = list(range(sl[name].start - 1, sl[name].stop - 1, step))
        out += list(zip(idx[:-1], idx[1:], strict=True))
    return out


class _Constraints:
    """The frequencies in use and their tables; frequencies join during the search
    (every bound computed before stays valid: it used fewer constraints)."""

    def __init__(self, builder: TableBuilder, structure: ControllerStructure,
                 stability: NominalStability | None, omega, deadline: float):
        self.builder, self.structure, self.stability = builder, structure, stability
        self.omega, self.p0, self.tables = builder.build(omega, deadline)
        self.refs = np.zeros(0)

    def set_refs(self, count: int) -> None:
        """``count`` reference frequencies of :func:`relative_box_bounds`, spread
        evenly in log10 ω inside the range of the frequencies in use."""
        w = np.unique(self.omega)
        if count <= 0 or w.size == 0:
            self.refs = np.zeros(0)
            return
        self.refs = np.geomspace(w[0], w[-1], count + 2)[1:-1]

    def add(self, omega: np.ndarray, deadline: float) -> None:
        w, p0, tab = self.builder.build(omega, deadline)
        if tab is None:
            return
        self.omega = np.concatenate([self.omega, w])
        self.p0 = np.concatenate([self.p0, p0])
        self.tables.extend(tab)

    def add_cuts(self, sign: int, x: np.ndarray, khf_db: float) -> int:
        """Entries for the plants that the root set x (gain khf_db) finds breaking a
        spec at the frequencies used; how many frequencies got one."""
        w, first = np.unique(self.omega, return_index=True)
        p0 = self.p0[first]
        ph, _, mag, _ = enclosure(self.structure, w, x[None, :], x[None, :])
        l0 = 10.0 ** ((khf_db + mag[0]) / 20.0) * np.abs(p0) * \
            np.exp(1j * (ph[0] + np.angle(p0) + (np.pi if sign < 0 else 0.0)))
        got, _, tab = self.builder.cuts(w, l0)
        if tab is None:
            return 0
        self.omega = np.concatenate([self.omega, got])
        self.p0 = np.concatenate([self.p0, p0[np.searchsorted(w, got)]])
        self.tables.extend(tab)
        return int(got.size)

    def __call__(self, sign, lo, hi):
        return self.state(sign, lo, hi)[0]

    def state(self, sign, lo, hi, inherited=None):
        """(bounds, unstable gaps, gaps found stable) of the boxes (:func:`_box_bounds`)."""
        return _box_bounds(self.tables, self.structure, self.omega, self.p0, sign, lo, hi,
                           self.stability, inherited)

    def relative(self, sign, lo, hi, cut: float) -> np.ndarray:
        """The largest of the boxes' bounds relative to each reference frequency
        (:func:`relative_box_bounds`), the references after the first only for the
        boxes still below ``cut``."""
        out = np.full(lo.shape[0], -np.inf)
        rows = np.arange(lo.shape[0])
        phase = phase_enclosure(self.structure, self.omega, lo, hi, None)
        for ref in self.refs:
            got = relative_box_bounds(self.tables, self.structure, self.omega, self.p0,
                                      sign[rows], lo[rows], hi[rows], self.stability, ref,
                                      (phase[0][rows], phase[1][rows]))
            out[rows] = np.maximum(out[rows], got)
            rows = rows[got < cut]
            if not rows.size:
                break
        return out


@dataclass
class _Search:
    """The open boxes of the branch and bound and what it has found."""

    lo: np.ndarray
    hi: np.ndarray
    sign: np.ndarray
    bound: np.ndarray
    unstable: np.ndarray          # (N, n_u, 2) gains [dB] proved unstable per box
    stable: np.ndarray            # (N, n_s, 2) gaps its test found no unstable pole in
    relative: np.ndarray          # (N,) its bound includes the relative ones
    best_db: float = math.inf     # the lowest relaxed point found
    best_x: np.ndarray | None = None
    best_sign: int = 1
    closed_min: float = math.inf  # least bound of the boxes pruned or at the resolution
    fine: tuple | None = None     # the boxes at the resolution (lo, hi, sign, bound)
    fine_at: int = 0              # the constraints' size when they were last bounded
    boxes: int = 0
    changed: bool = False         # a new best point since it was last checked
    rel_tried: int = 0            # boxes given relative bounds, and those that rose
    rel_rose: int = 0
    rel_wait: int = 0             # split steps left without relative bounds
    rel_backoff: int = 1          # and the next wait when they are not worth their cost

    def lower(self) -> float:
        fine = self.fine[3].min() if self.fine is not None and self.fine[3].size else math.inf
        return float(min(self.closed_min, fine,
                         self.bound.min() if self.bound.size else math.inf))

    def keep_fine(self, lo, hi, sign, bound, at: int) -> None:
        """Set aside boxes at the resolution (not split again; bounded again when
        constraints join: their bound, computed with fewer, may rise)."""
        if self.fine is None:
            self.fine, self.fine_at = (lo, hi, sign, bound), at
        else:
            self.fine = tuple(np.concatenate([a, b]) for a, b in
                              zip(self.fine, (lo, hi, sign, bound), strict=True))

    def rebound_fine(self, ev, at: int) -> None:
        """Bound the boxes set aside again with the constraints of now (``at``: their
        size), each the larger of its old and new bound (both valid)."""
        if self.fine is None or at == self.fine_at or not self.fine[3].size:
            return
        lo, hi, sign, bound = self.fine
        self.fine = (lo, hi, sign, np.maximum(bound, ev(sign, lo, hi)))
        self.fine_at = at

    def take(self, pick: np.ndarray) -> tuple[np.ndarray, ...]:
        """Remove the boxes ``pick`` (a boolean mask) and return them."""
        got = tuple(getattr(self, name)[pick] for name in _FIELDS)
        for name in _FIELDS:
            setattr(self, name, getattr(self, name)[~pick])
        return got

    def append(self, keep: np.ndarray, *arrays: np.ndarray) -> None:
        """Add the rows ``keep`` of (lo, hi, sign, bound, unstable, stable, relative)."""
        for name, new in zip(_FIELDS, arrays, strict=True):
            old = getattr(self, name)
            new = new[keep]
            if new.ndim == 3 and new.shape[1] != old.shape[1]:  # pad the narrower
                width = max(new.shape[1], old.shape[1])
                old, new = (np.concatenate([v, np.full((v.shape[0], width - v.shape[1], 2),
                                                      np.nan)], axis=1)
                            for v in (old, new))
            setattr(self, name, np.concatenate([old, new]))


_FIELDS = ("lo", "hi", "sign", "bound", "unstable", "stable", "relative")


def _evaluate(search: _Search, ev: _Constraints, lo: np.ndarray, hi: np.ndarray,
              sign: np.ndarray, cut: float, tol: float, parent=None) -> None:
    """Bound the boxes, keep those below the incumbent (``cut``); evaluate the
    centres of those kept (the relaxation's upper bound, which closes the search
    and whose failures choose the constraints that join: evaluating only the
    least-bound boxes' centres left houpis's best point at 149 dB against a
    bound of 130.6).

    parent : (bound (B,) [dB], unstable, stable) of the box each was split from, or
    None. A sub-box holds fewer root sets, so its least feasible gain is at least
    its parent's: the larger of the two bounds is a bound (each computed with the
    constraints of its time, both valid); its stability verdicts hold too."""
    inherited = None if parent is None else parent[1:]
    bound, unstable, stable = ev.state(sign, lo, hi, inherited)
    if parent is not None:
        bound = np.maximum(bound, parent[0])
    search.boxes += lo.shape[0]
    pick = np.flatnonzero(bound < cut - tol)
    if pick.size:
        mid = 0.5 * (lo[pick] + hi[pick])
        point = ev.state(sign[pick], mid, mid, (unstable[pick], stable[pick]))[0]
        i = int(np.argmin(point))
        if point[i] < search.best_db:
            search.best_db = float(point[i])
            search.best_x = mid[i].copy()
            search.best_sign = int(sign[pick][i])
            search.changed = True
    keep = bound < cut - tol
    if np.any(~keep):
        search.closed_min = min(search.closed_min, float(bound[~keep].min()))
    search.append(keep, lo, hi, sign, bound, unstable, stable,
                  np.zeros(lo.shape[0], dtype=bool))


_REL_WORTH = 0.05    # relative bounds pay when they raise at least this share of boxes
_REL_MAX_WAIT = 32   # split steps at most between two tries of them
_REL_MIN_SPREAD = 3.0  # boxes whose factors move the loop less [deg + dB] get none


def _split(search: _Search, ev, opts: LowerBoundOptions, omega: np.ndarray,
           structure: ControllerStructure, pairs: list[tuple[int, int]], cut: float) -> None:
    """One step: the ``opts.batch`` open boxes of least bound split in two across the
    coordinate whose factor's phase and magnitude ranges are widest at the frequencies
    used (a coordinate that hardly moves the loop there is split last)."""
    n = min(opts.batch, search.bound.size)
    mask = np.zeros(search.bound.size, dtype=bool)
    mask[np.argpartition(search.bound, n - 1)[:n] if n < search.bound.size else
         slice(None)] = True
    lo, hi, sign, bound, unstable, stable, relative = search.take(mask)
    w = np.unique(omega)
    if w.size > 12:  # a spread dozen says which coordinate matters
        w = w[np.unique(np.linspace(0, w.size - 1, 12).round().astype(int))]
    spread = factor_widths(structure, w, lo, hi)
    # a box that hardly moves the loop is bounded as well per frequency as relative
    todo = ~relative & (spread.sum(axis=1) >= _REL_MIN_SPREAD)
    if search.rel_wait > 0:
        search.rel_wait -= 1
    elif ev.refs.size and todo.any():
        # the relative bounds, once per box and only for a box about to be split:
        # one whose bound rises goes back among the open boxes (or is closed)
        new = np.maximum(bound[todo], ev.relative(sign[todo], lo[todo], hi[todo],
                                                  cut - opts.tol_db))
        # a box goes back when it rose past the batch's largest bound (it would not
        # have been split now); one that rose less is split with its new bound
        back = np.zeros(bound.size, dtype=bool)
        back[todo] = new > bound.max() + opts.tol_db
        bound = bound.copy()
        bound[todo] = new
        search.rel_tried += int(todo.sum())
        search.rel_rose += int(back.sum())
        if back.sum() < _REL_WORTH * todo.sum():  # seldom worth it: wait, longer each time
            search.rel_wait = search.rel_backoff
            search.rel_backoff = min(2 * search.rel_backoff, _REL_MAX_WAIT)
        else:
            search.rel_backoff = 1
        if back.any():
            keep = bound[back] < cut - opts.tol_db
            if np.any(~keep):
                search.closed_min = min(search.closed_min, float(bound[back][~keep].min()))
            search.append(keep, lo[back], hi[back], sign[back], bound[back], unstable[back],
                          stable[back], np.ones(int(back.sum()), dtype=bool))
            lo, hi, sign, bound = lo[~back], hi[~back], sign[~back], bound[~back]
            unstable, stable, spread = unstable[~back], stable[~back], spread[~back]
        if lo.shape[0] == 0:
            return
    width = hi - lo
    score = spread + 1e-3 * width
    score = np.where(width >= opts.min_width, score, -1.0)
    k = np.argmax(score, axis=1)
    r = np.arange(lo.shape[0])
    fine = score[r, k] < 0
    if fine.any():
        search.keep_fine(lo[fine], hi[fine], sign[fine], bound[fine], ev.omega.size)
    lo, hi, sign, k = lo[~fine], hi[~fine], sign[~fine], k[~fine]
    bound, unstable, stable = bound[~fine], unstable[~fine], stable[~fine]
    if lo.shape[0] == 0:
        return
    r = np.arange(lo.shape[0])
    mid = 0.5 * (lo[r, k] + hi[r, k])
    lo2, hi2 = lo.copy(), hi.copy()
    hi[r, k] = mid
    lo2[r, k] = mid
    lo = np.concatenate([lo, lo2])
    hi = np.concatenate([hi, hi2])
    sign = np.concatenate([sign, sign])
    parent = tuple(np.concatenate([v, v]) for v in (bound, unstable, stable))
    ordered = np.ones(lo.shape[0], dtype=bool)
    for a, b in pairs:  # a box wholly with x_a > x_b holds only reorderings
        ordered &= lo[:, a] <= hi[:, b]
    _evaluate(search, ev, lo[ordered], hi[ordered], sign[ordered], cut, opts.tol_db,
              tuple(v[ordered] for v in parent))


def _stability(problem: Problem, structure: ControllerStructure, box, zeta
               ) -> NominalStability | None:
    """The nominal loop's stability test, or None for a plant without polynomials
    (measured, or a callable family): then only the sign is kept."""
    try:
        plant = stability_poly(problem, problem.plant.nominal_values(), structure)
    except NotImplementedError:
        return None
    if isinstance(plant, NyquistPlant):
        return None
    return NominalStability(structure, plant, box, zeta)


_REFINE_ROUNDS = 12
_REFINE_EVERY_S = 2.0   # at most this often (and 5 times the check's own time) before
                        # the search has closed [s]


def _worst_frequencies(problem: Problem, structure: ControllerStructure, sign: int,
                       x: np.ndarray, omega: np.ndarray, count: int = 4) -> np.ndarray:
    """The check frequencies, not yet used, where the relaxation's best root set
    (x with its gain) breaks a counted spec worst (the tracking spread for
    tracking): where the constraints between the used frequencies are loosest."""
    from ..analysis.check import verify_continuous
    from ..model.design import Design

    g = Parametrization(structure, sign).to_zpk(x)
    rep = verify_continuous(problem, Design(g, None, problem=problem.name),
                            time_domain=False, box_search=False)
    specs, _ = counted_specs(problem)
    names = {sp.name for sp in specs if sp.kind != "tracking"}
    worst = np.full(rep.omega.size, -np.inf)
    for c in rep.checks:
        if c.spec in names and np.size(c.excess_by_frequency) == rep.omega.size:
            worst = np.maximum(worst, c.excess_by_frequency)
    if rep.spread is not None and any(sp.kind == "tracking" for sp in specs):
        t = problem.tracking_spec
        ex = np.where(t.active(rep.omega), rep.spread.family_db - rep.spread.allowed_db,
                      -np.inf)
        worst = np.maximum(worst, np.nan_to_num(ex, nan=-np.inf))
    grid = np.union1d(problem.check_omega, problem.design_omega)
    ok = np.isin(rep.omega, grid) & ~np.isin(rep.omega, omega) & \
        (worst > problem.verification.tolerance_db)
    picked: list[float] = []
    for i in np.flatnonzero(ok)[np.argsort(-worst[ok])]:  # worst first, a peak each
        if all(abs(math.log10(rep.omega[i] / w)) > 0.05 for w in picked):
            picked.append(float(rep.omega[i]))
        if len(picked) >= count:
            break
    return np.array(picked)


@dataclass
class _Refiner:
    """Adds the check frequencies where the best root set found breaks a spec."""

    problem: Problem
    structure: ControllerStructure
    rounds: int = 0
    last: float = -math.inf
    added: list = field(default_factory=list)
    held: bool = False   # the last best root set checked met every counted spec
    plant_cuts: int = 0  # entries of plants the first choice missed
    cost: float = 0.0    # seconds of the last check
    cut_short: bool = False  # the deadline came with check frequencies left to add

    def __call__(self, search: _Search, cons: _Constraints, deadline: float,
                 closed: bool) -> bool:
        """True when frequencies were added (the best point re-evaluated with them)."""
        now = time.perf_counter()
        if search.best_x is None or not math.isfinite(search.best_db) or \
                self.rounds >= _REFINE_ROUNDS or not search.changed or \
                (not closed and now - self.last < max(_REFINE_EVERY_S, 5.0 * self.cost)):
            return False
        search.changed = False
        x = np.concatenate([[search.best_db / 20.0], search.best_x])
        more = _worst_frequencies(self.problem, self.structure, search.best_sign, x,
                                  cons.omega)
        self.last = time.perf_counter()
        self.cost = self.last - now
        cut = cons.add_cuts(search.best_sign, search.best_x, search.best_db)
        self.held = more.size == 0 and cut == 0
        if self.held:
            return False
        if time.perf_counter() > deadline:  # constraints left to add: not finished
            self.cut_short = more.size > 0
            return False
        if more.size:
            cons.add(more, deadline)
        self.added += [float(w) for w in more]
        self.plant_cuts += cut
        self.rounds += 1
        s = np.array([float(search.best_sign)])
        search.best_db = float(cons(s, search.best_x[None, :], search.best_x[None, :])[0])
        search.changed = True
        return True


def _search(cons: _Constraints, refine: _Refiner, lo0: np.ndarray, hi0: np.ndarray,
            signs: list[int], opts: LowerBoundOptions, cut: float, deadline: float
            ) -> tuple[_Search, bool]:
    """Best first from the whole root box until the deadline; (the search, closed:
    the bound within ``tol_db`` of the best point, no frequency left to add)."""
    d = lo0.size
    s = np.array(signs, float)
    search = _Search(np.zeros((0, d)), np.zeros((0, d)), np.zeros(0), np.zeros(0),
                     np.zeros((0, 0, 2)), np.zeros((0, 0, 2)), np.zeros(0, dtype=bool))
    _evaluate(search, cons, np.repeat(lo0[None, :], s.size, axis=0),
              np.repeat(hi0[None, :], s.size, axis=0), s, cut, opts.tol_db)
    pairs = _order_groups(cons.structure)
    while True:
        search.rebound_fine(cons, cons.omega.size)
        closed = d == 0 or search.bound.size == 0 or \
            search.lower() >= search.best_db - opts.tol_db
        if search.lower() < cut - opts.tol_db and refine(search, cons, deadline, closed):
            continue
        if closed:
            if d == 0:  # the box is a point: its bound with every frequency added
                search.bound = np.zeros(0)
                search.closed_min = float(np.min(cons(s, np.zeros((s.size, 0)),
                                                      np.zeros((s.size, 0)))))
            return search, not refine.cut_short
        if time.perf_counter() > deadline:
            return search, False
        _split(search, cons, opts, cons.omega, cons.structure, pairs, cut)


def constraint_tables(problem: Problem, opts: LowerBoundOptions, extra: np.ndarray = ()
                      ) -> tuple[np.ndarray, np.ndarray, CellTables | None, dict]:
    """(frequencies [rad/s], P0 there, the cell tables, what was used) at
    :func:`bound_frequencies` and ``extra`` check frequencies, no deadline."""
    builder = _builder(problem, opts)
    omega = np.union1d(bound_frequencies(problem, opts.per_decade, builder.specs),
                       np.asarray(extra, float))
    omega, p0, tables = builder.build(omega)
    return omega, p0, tables, _info(builder)


def _builder(problem: Problem, opts: LowerBoundOptions) -> TableBuilder:
    return TableBuilder(problem, n_cells=opts.n_cells, keep=opts.k_keep,
                        max_plants=opts.max_plants, pair_plants=opts.pair_plants)


def _info(builder: TableBuilder) -> dict:
    return {"dropped_specs": builder.dropped, "plants": int(builder.values.shape[0]),
            "sampling": builder.how, "plants_per_frequency": builder.used}


def khf_lower_bound(problem: Problem, *, root_range: tuple[float, float] | None = None,
                    options: LowerBoundOptions | None = None) -> KhfLowerBound:
    """A proven lower bound on khf for ``problem``'s controller structure.

    Parameters
    ----------
    problem : Problem
        A SISO problem (continuous; a sampled-data problem returns None with a note;
        fixed controller elements are absorbed into the plant and their khf added).
    root_range : (ω_lo, ω_hi) [rad/s], optional
        The box of every root magnitude (default ``problem.root_range``; the
        synthesizer's design.json ``root_range`` when it searched a wider one).
    options : LowerBoundOptions

    Returns
    -------
    KhfLowerBound
    """
    opts = options or LowerBoundOptions()
    t0 = time.perf_counter()
    deadline = t0 + opts.seconds
    box = tuple(float(v) for v in (root_range or problem.root_range))
    if problem.digital is not None:
        return KhfLowerBound(None, root_range=box, note="not computed for sampled-data "
                             "problems (the structure's roots are z-plane roots)")
    fixed_db = 0.0
    if problem.controller.fixed is not None:
        fixed_db = 20.0 * math.log10(abs(problem.controller.fixed.gain))
        problem = absorb_fixed(problem)
    structure = problem.controller
    try:
        signs, _ = controller_signs(problem, structure)
    except NotImplementedError:
        signs = [1, -1]
    builder = _builder(problem, opts)
    omega = bound_frequencies(problem, opts.per_decade, builder.specs)
    # the tables may take at most half the time; the frequencies left out are only
    # constraints not used (the search adds the check frequencies that matter)
    cons = _Constraints(builder, structure, _stability(problem, structure, box, opts.zeta),
                        omega, t0 + 0.5 * opts.seconds)
    t_tab = time.perf_counter() - t0
    common = dict(root_range=box, zeta=opts.zeta, signs=tuple(signs), table_seconds=t_tab,
                  n_plants=int(builder.values.shape[0]))
    info = _info(builder)
    info.pop("plants")
    if cons.tables is None:
        return KhfLowerBound(None, seconds=t_tab, note="no spec applies on the check grid",
                             extra=info, **common)
    info["frequencies_left_out"] = int(omega.size - cons.omega.size)
    cons.set_refs(opts.refs)
    lo0, hi0 = _root_box(structure, box, opts.zeta)
    cut = math.inf if opts.incumbent_db is None else opts.incumbent_db - fixed_db
    refine = _Refiner(problem, structure)
    search, finished = _search(cons, refine, lo0, hi0, signs, opts, cut, deadline)
    low = search.lower()
    common["n_frequencies"] = int(cons.omega.size)
    info.update(relative_references=[float(w) for w in cons.refs],
                relative_tried=search.rel_tried, relative_rose=search.rel_rose)
    info.update(refinement_rounds=refine.rounds, added_frequencies=refine.added,
                plant_cuts=refine.plant_cuts,
                relaxed_optimum_holds=refine.held)
    point = None
    if search.best_x is not None and math.isfinite(search.best_db):
        x = np.concatenate([[search.best_db / 20.0], search.best_x])
        g = Parametrization(structure, search.best_sign).to_zpk(x)
        point = {"controller": g.describe(), "x": [float(v) for v in x],
                 "sign": search.best_sign}
    relaxed = search.best_db + fixed_db if math.isfinite(search.best_db) else None
    seconds = time.perf_counter() - t0
    if low == math.inf:
        return KhfLowerBound(None, search.boxes, seconds, finished, relaxed, point,
                             note="no root set of the box meets the constraints: no "
                             "controller of this structure meets the specs", extra=info,
                             **common)
    if low <= _FLOOR_DB + 1.0:
        return KhfLowerBound(None, search.boxes, seconds, finished, relaxed, point,
                             note="the specs at these frequencies do not bound khf from "
                             "below in this box", extra=info, **common)
    return KhfLowerBound(low + fixed_db, search.boxes, seconds, finished, relaxed, point,
                         extra=info, **common)


def design_lower_bound(problem: Problem, design, certified: bool, seconds: float,
                       say=None) -> KhfLowerBound:
    """:func:`khf_lower_bound` for the box a synthesis searched (design.json's
    ``root_range``), pruned against the design's khf when it is certified."""
    box = design.extra.get("root_range") or problem.root_range
    inc = design.khf_db if certified and math.isfinite(design.khf_db) else None
    if say:
        say(f"lower bound on khf: branch and bound over the root box [{box[0]:.4g}, "
            f"{box[1]:.4g}] rad/s for {seconds:g} s …")
    got = khf_lower_bound(problem, root_range=(float(box[0]), float(box[1])),
                          options=LowerBoundOptions(seconds=seconds, incumbent_db=inc))
    if say:
        say(got.sentence(design.khf_db))
    return got


def lower_bound_entries(bound: KhfLowerBound | None, khf_db: float | None) -> dict:
    """design.json's ``khf_lower_bound_db`` and ``khf_lower_bound`` (CONTRACT §10);
    ``bound`` None: not computed (``--lower-bound 0``)."""
    if bound is None:
        return {"khf_lower_bound_db": None,
                "khf_lower_bound": {"boxes_explored": 0, "seconds": 0.0, "finished": False,
                                    "note": "not computed (lower bound time 0)"}}
    details = bound.to_dict()
    details["statement"] = bound.sentence(khf_db)
    if bound.db is not None and khf_db is not None and math.isfinite(khf_db):
        details["gap_db"] = khf_db - bound.db
    return {"khf_lower_bound_db": bound.db, "khf_lower_bound": details}

"""QFT bounds on the Nichols chart: every spec's forbidden |L0| at every frequency.

For a nominal-loop phase ψ and a template point t_i = P_i/P0 = τ_i e^{jθ_i},
every closed-loop spec becomes a quadratic inequality in the nominal loop
magnitude l = |L0(jω)|::

    a·l² + 2·b·l + c ≥ 0     (allowed)

whose roots give the forbidden magnitude interval(s) of that plant; the bound
at (ω, ψ) is the union over plants (tracking: over ordered plant pairs). Here
each spec at each frequency goes to the kernel that fits it (:func:`spec_bound`):

- tracking and stability, by default on large templates: a search along each
  phase's ray, linear in the template size (:mod:`qftsynth.qft.raysearch`);
- otherwise the quadratics of every plant, or for tracking of every ordered
  plant pair, the brute-force reference (``pairs="all"``), and general specs
  from their terms (:mod:`qftsynth.qft.quadratic`);
- unions and tables of intervals: :mod:`qftsynth.qft.intervals`; the boundary
  points for ``pairs="boundary"``: :mod:`qftsynth.qft.boundary`.

Bounds are kept multi-valued: at each (ω, ψ) up to ``k_max`` disjoint
forbidden intervals of |L0| in dB (−inf/+inf allowed), NaN-padded. When a
union has more pieces than ``k_max``, the smallest allowed gaps are filled,
which only forbids more (conservative). Where a template spans less than two
phase steps the bounds are computed on a finer phase grid too
(:func:`fine_factors`, ``Bounds.fine``).

Takes: Problem and Templates.  Returns: :class:`Bounds`.

References
----------
Chait, Y., Yaniv, O. (1993). Multi-input/single-output computer-aided control
design using the quantitative feedback theory. Int. J. Robust Nonlinear
Control 3(1), 47–54.
Horowitz, I. (1993). Quantitative Feedback Design Theory (QFT). QFT Publications.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from ..model.problem import Problem, Spec
from .boundary import template_boundary
from .intervals import to_db, union_nan, union_rows
from .quadratic import general_bound, per_plant_bound, tracking_pair_bound
from .raysearch import stability_nearest, tracking_spread
from .templates import Templates
from .templates import templates as compute_templates

__all__ = [
    "Bounds",
    "Infeasibility",
    "bounds",
    "spec_bound",
    "bracketing_nodes",
    "fine_factors",
]


@dataclass(frozen=True)
class Infeasibility:
    """A spec that no controller can meet at one frequency."""

    spec: str
    omega: float
    reason: str


@dataclass(frozen=True)
class Bounds:
    """Forbidden regions of the nominal loop L0(jω) on the Nichols chart.

    Attributes
    ----------
    omega : ndarray, shape (n_freq,) [rad/s]
    phase_deg : ndarray, shape (n_phase,) [deg]
        Nominal-loop phase grid over one period, [−360, 0).
    forbidden : ndarray, shape (n_freq, n_phase, k_max, 2) [dB]
        Intersection of all specs: disjoint forbidden intervals (lo, hi) of
        |L0| in dB, sorted, NaN-padded.
    spec_names : tuple of str, length n_spec
    spec_forbidden : ndarray, shape (n_spec, n_freq, n_phase, k_max, 2) [dB]
        The same per spec (all NaN where the spec is inactive).
    spec_active : ndarray of bool, shape (n_spec, n_freq)
    infeasible : tuple of Infeasibility
    nominal_response : ndarray of complex, shape (n_freq,)
        P0(jω) at ``omega`` (to turn controller values into loop values).
    sampling : str
        How the templates were sampled.
    fine : tuple, one entry per frequency
        None, or the intersection's intervals on a finer uniform phase grid of
        that frequency, shape (n_phase·r, k_max, 2) for an integer r > 1 (its
        nodes −360 + 360·i/(n_phase·r); every r-th one is a node of
        ``phase_deg``, with the same intervals as ``forbidden``). Computed where
        the template spans less than two phase steps: there the bound's allowed
        windows can be narrower than the grid (a tracking band of 10⁻⁵ dB far
        below crossover allows a moderate |L0| only in a window of a few
        hundredths of a degree). :meth:`margin_db` and the global stage read it;
        the per-spec tables, the NLP's smoothed fields and the plots stay on
        ``phase_deg``.
    """

    omega: np.ndarray
    phase_deg: np.ndarray
    forbidden: np.ndarray
    spec_names: tuple[str, ...]
    spec_forbidden: np.ndarray
    spec_active: np.ndarray
    infeasible: tuple[Infeasibility, ...]
    nominal_response: np.ndarray
    sampling: str = ""
    fine: tuple = ()

    def __post_init__(self) -> None:
        nf, nph = self.omega.size, self.phase_deg.size
        if self.fine and len(self.fine) != nf:
            raise ValueError(f"Bounds.fine must have one entry per frequency ({nf}), got "
                             f"{len(self.fine)}")
        for t in self.fine:
            if t is not None and (t.shape[0] % nph or t.shape[1:] != self.forbidden.shape[2:]):
                raise ValueError(f"a Bounds.fine table must be ({nph}·r, "
                                 f"{self.forbidden.shape[2]}, 2), got {t.shape}")
        if self.forbidden.ndim != 4 or self.forbidden.shape[:2] != (nf, nph) or \
                self.forbidden.shape[3] != 2:
            raise ValueError(f"Bounds.forbidden must be ({nf}, {nph}, k, 2), got "
                             f"{self.forbidden.shape}")
        if self.spec_forbidden.shape[0] != len(self.spec_names):
            raise ValueError("Bounds.spec_forbidden must have one entry per spec")

    @property
    def k_max(self) -> int:
        return self.forbidden.shape[2]

    def table(self, j: int) -> np.ndarray:
        """The finest intersection table at frequency index j, shape (m, k_max, 2)
        on the uniform grid −360 + 360·i/m."""
        if self.fine and self.fine[j] is not None:
            return self.fine[j]
        return self.forbidden[j]

    def frequency_index(self, omega: float) -> int:
        """Index of a bound frequency (exact up to 1e-9 relative)."""
        idx = np.flatnonzero(np.isclose(self.omega, omega, rtol=1e-9, atol=0.0))
        if idx.size == 0:
            raise KeyError(f"no bound at ω = {omega:g} rad/s (bound frequencies: "
                           f"{', '.join(f'{w:g}' for w in self.omega)})")
        return int(idx[0])

    def margin_db(self, omega: float | int, mag_db: np.ndarray, phase_deg: np.ndarray, *,
                  spec: str | None = None, by_index: bool = False) -> np.ndarray:
        """Signed distance [dB] of nominal-loop points from the forbidden region.

        Positive: allowed, by that many dB; negative: forbidden, that deep.
        Between phase nodes the forbidden set is the union of both bracketing
        nodes' sets (conservative).

        Parameters
        ----------
        omega : float, or int with ``by_index=True``
            A bound frequency [rad/s] (or its index).
        mag_db, phase_deg : array_like, broadcastable
            Nominal loop magnitude [dB] and phase [deg] (any unwrapping).
        spec : str, optional
            One spec's bound instead of the intersection.
        """
        j = int(omega) if by_index else self.frequency_index(float(omega))
        table = self.table(j) if spec is None else \
            self.spec_forbidden[self.spec_names.index(spec), j]
        mag = np.asarray(mag_db, dtype=float)
        ph = np.asarray(phase_deg, dtype=float)
        mag, ph = np.broadcast_arrays(mag, ph)
        i0, i1 = bracketing_nodes(table.shape[0], ph)
        both = np.concatenate([table[i0], table[i1]], axis=-2)  # (..., 2k, 2)
        flat = both.reshape(-1, both.shape[-2], 2)
        merged = union_nan(flat[..., 0].copy(), flat[..., 1].copy(), flat.shape[1])
        merged = merged.reshape(*mag.shape, flat.shape[1], 2)
        return _signed_distance(merged, mag)

    def allowed(self, omega: float, mag_db: np.ndarray, phase_deg: np.ndarray) -> np.ndarray:
        return self.margin_db(omega, mag_db, phase_deg) >= 0.0

    def lowest_allowed_db(self, index: int) -> np.ndarray:
        """Per phase, the top of the highest forbidden interval (the classic
        'performance bound' read from below), shape (n_phase,); −inf if none."""
        hi = self.forbidden[index, :, :, 1]
        out = np.nanmax(np.where(np.isnan(hi), -np.inf, hi), axis=-1)
        return out

    def to_dict(self) -> dict:
        """JSON-friendly form (intervals as lists; inf as strings)."""
        def clean(a: np.ndarray):
            out = np.where(np.isnan(a), None, a).tolist() if a.size else []
            return _replace_inf(out)
        return {
            "format": "qftsynth.bounds/1",
            "omega": self.omega.tolist(),
            "phase_deg": self.phase_deg.tolist(),
            "sampling": self.sampling,
            "spec_names": list(self.spec_names),
            "spec_active": self.spec_active.tolist(),
            "infeasible": [{"spec": i.spec, "omega": i.omega, "reason": i.reason}
                           for i in self.infeasible],
            "forbidden_db": clean(self.forbidden),
        }


def bracketing_nodes(n_nodes: int, phase_deg: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Indices (i0, i1) of the phase nodes −360 + 360·i/n_nodes that bracket each
    phase (any winding); i0 = i1 on a node (to 1e-9 of a step)."""
    pos = np.mod(np.mod(phase_deg, 360.0) * (n_nodes / 360.0), n_nodes)
    i0 = np.floor(pos).astype(int) % n_nodes
    on_node = np.abs(pos - np.round(pos)) <= 1e-9
    i0 = np.where(on_node, np.round(pos).astype(int) % n_nodes, i0)
    i1 = np.where(on_node, i0, (i0 + 1) % n_nodes)
    return i0, i1


def _replace_inf(obj):
    if isinstance(obj, list):
        return [_replace_inf(x) for x in obj]
    if isinstance(obj, float) and math.isinf(obj):
        return "inf" if obj > 0 else "-inf"
    return obj


def _signed_distance(intervals: np.ndarray, x: np.ndarray) -> np.ndarray:
    """min_j max(lo_j − x, x − hi_j) over disjoint intervals; +inf if none."""
    lo = intervals[..., 0]
    hi = intervals[..., 1]
    with np.errstate(invalid="ignore"):
        d = np.maximum(lo - x[..., None], x[..., None] - hi)
    d = np.where(np.isnan(d), np.inf, d)
    return np.min(d, axis=-1)


# ---------------------------------------------------------------------------
# one spec at one frequency
# ---------------------------------------------------------------------------

# template sizes from which method="auto" searches: below, the quadratics are cheaper
# (fip_paper family, 720 phases, per frequency: stability 14 ms search against 11 ms
# per-plant at 640 plants, 23 ms at 1,280; tracking 20 ms against 38 ms pairs at 40)
_SEARCH_MIN_PLANTS = {"tracking": 32, "stability": 800}


def spec_bound(spec: Spec, rel: np.ndarray, p_abs: np.ndarray, p0_abs: float, omega: float,
               phase_deg: np.ndarray, *, k_max: int = 4, method: str = "auto",
               pair_rows: np.ndarray | None = None,
               general: tuple[np.ndarray, ...] | None = None) -> np.ndarray:
    """Forbidden |L0| intervals of one spec at one frequency.

    Parameters
    ----------
    spec : Spec
    rel : ndarray of complex, shape (n_plants,)
        Template relative to the nominal, P_i/P0 at ``omega``.
    p_abs : ndarray, shape (n_plants,)
        |P_i(jω)| (input disturbance).
    p0_abs : float
        |P0(jω)| (control effort).
    omega : float [rad/s]
    phase_deg : ndarray, shape (n_phase,)
        Nominal-loop phase grid.
    k_max : int
    method : {"auto", "search", "quadratic"}
        "search": the specs that depend on the template only through the
        distances from −L0 to the inverse template points P0/P_i are searched
        along each phase's ray, in time linear in the template size: tracking
        (the spread max_i|T_i| / min_i|T_i|,
        :func:`~qftsynth.qft.raysearch.tracking_spread`) and stability with W > 1
        (the nearest point, :func:`~qftsynth.qft.raysearch.stability_nearest`).
        "quadratic": the quadratic inequality of every plant and, for tracking,
        of every ordered plant pair, O(n²): the brute-force reference. "auto"
        (default): the search from ``_SEARCH_MIN_PLANTS`` template points on
        (tracking 32, stability 800: below, the quadratics cost less than the
        search's fixed cost of 10 to 20 ms per frequency at 720 phases). Both
        are exact up to rounding. Other specs always use their per-plant
        quadratics.
    pair_rows : ndarray of int, optional
        ``method="quadratic"`` only: template rows that enter the tracking pairs
        (default all).
    general : tuple of 4 ndarray of complex, shape (n_plants,), optional
        General and margins specs (``spec.is_general``), required for them:
        (A, B/P0, C, D/P0) of each template plant at ``omega``
        (:func:`~qftsynth.qft.quadratic.general_quadratic`).

    Returns
    -------
    ndarray, shape (n_phase, k_max, 2) [dB], NaN-padded.
    """
    if method not in ("auto", "search", "quadratic"):
        raise ValueError("method must be 'auto', 'search' or 'quadratic'")
    if pair_rows is not None and method != "quadratic":
        raise ValueError("pair_rows needs method='quadratic'")
    if spec.is_general:
        if general is None:
            raise ValueError(f"{spec.kind} bound needs its terms (A, B/P0, C, D/P0)")
        return to_db(_drop_degenerate(general_bound(general, float(spec.upper_mag(omega)),
                                                    np.deg2rad(phase_deg), k_max)))
    return to_db(_spec_bound_linear(spec, rel, p_abs, p0_abs, omega, phase_deg, k_max,
                                    pair_rows, method))


def _spec_bound_linear(spec: Spec, rel: np.ndarray, p_abs: np.ndarray, p0_abs: float,
                       omega: float, phase_deg: np.ndarray, k_max: int,
                       pair_rows: np.ndarray | None, method: str = "auto") -> np.ndarray:
    return _drop_degenerate(_spec_bound_kernels(spec, rel, p_abs, p0_abs, omega, phase_deg,
                                                k_max, pair_rows, method))


def _drop_degenerate(table: np.ndarray) -> np.ndarray:
    """Remove zero-width pieces (lo >= hi: a tangent quadratic forbids nothing, but its
    rounded roots can leave a point), keeping pieces first and NaN padding last."""
    bad = table[..., 0] >= table[..., 1]  # False for NaN padding
    if not np.any(bad):
        return table
    table = table.copy()
    table[bad] = np.nan
    order = np.argsort(np.isnan(table[..., 0]), axis=-1, kind="stable")
    return np.take_along_axis(table, order[..., None], axis=-2)


def _spec_bound_kernels(spec: Spec, rel: np.ndarray, p_abs: np.ndarray, p0_abs: float,
                        omega: float, phase_deg: np.ndarray, k_max: int,
                        pair_rows: np.ndarray | None, method: str = "auto") -> np.ndarray:
    psi = np.deg2rad(phase_deg)
    if method == "auto":
        method = "search" if np.size(rel) >= _SEARCH_MIN_PLANTS.get(spec.kind, np.inf) \
            else "quadratic"
    if method == "search" and spec.kind in ("tracking", "stability"):
        level = float(spec.upper_mag(omega))
        if spec.kind == "tracking":
            level /= float(spec.lower_mag(omega))
        if spec.kind == "tracking" or level > 1.0:
            bad = np.flatnonzero(np.isnan(rel))
            if bad.size:  # no silent answer: a NaN plant has no |T|
                raise ValueError(f"{spec.kind} bound: template point {int(bad[0])} is NaN at "
                                 f"ω = {omega:g} rad/s")
            if spec.kind == "tracking":
                return tracking_spread(rel, psi, level, k_max)
            return stability_nearest(rel, psi, level, k_max)
    tau = np.abs(rel)
    theta = np.angle(rel)
    if spec.kind == "tracking":
        delta = float(spec.upper_mag(omega) / spec.lower_mag(omega))
        rows = np.arange(tau.size) if pair_rows is None else np.asarray(pair_rows)
        return tracking_pair_bound(tau[rows], theta[rows], psi, delta, k_max)
    return per_plant_bound(spec.kind, float(spec.upper_mag(omega)), tau, theta, p_abs, p0_abs,
                           psi, k_max)


# ---------------------------------------------------------------------------
# all specs
# ---------------------------------------------------------------------------

# Finer phase grids where the template is narrow (Bounds.fine): at least this many
# nodes across the template's phase extent, at most this refinement of the grid,
# and at most this many (template point × phase node) evaluations in all (a budget
# shared by the refined frequencies, the narrowest first: about 5 s on this machine).
_FINE_NODES_ACROSS = 6
_FINE_MAX_FACTOR = 128
_FINE_BUDGET = 2.0e7


def fine_factors(rel: np.ndarray, n_phase: int) -> np.ndarray:
    """Refinement r of the phase grid at each frequency (1 = none): where the
    template ``rel`` (n_plants, n_freq) spans less than two phase steps,
    r = ⌈_FINE_NODES_ACROSS · step / extent⌉ (at most _FINE_MAX_FACTOR), cut back,
    the widest templates first, to fit _FINE_BUDGET."""
    step = 360.0 / n_phase
    # (rel = P/P0 is 1 at the nominal: a narrow template's angles are all near 0)
    extent = np.degrees(np.ptp(np.angle(rel), axis=0)) if rel.size else np.zeros(rel.shape[1])
    r = np.ones(rel.shape[1], dtype=int)
    narrow = (extent < 2.0 * step) & (rel.shape[0] > 1)
    with np.errstate(divide="ignore"):
        want = np.ceil(_FINE_NODES_ACROSS * step / np.maximum(extent, 1e-12))
    r[narrow] = np.clip(want[narrow], 2, _FINE_MAX_FACTOR).astype(int)
    while np.sum(r[r > 1]) * n_phase * rel.shape[0] > _FINE_BUDGET:
        k = int(np.argmax(r))
        r[k] = r[k] // 2 if r[k] > 3 else 1
    return r


def bounds(problem: Problem, templates: Templates | None = None, *, n_phase: int = 360,
           k_max: int = 4, pairs: str = "none", n_jobs: int = 1, fine: bool = True) -> Bounds:
    """Compute the QFT bounds of every spec at the template frequencies.

    Parameters
    ----------
    problem : Problem
    templates : Templates, optional
        Default: ``qftsynth.templates(problem)`` at the design frequencies.
    n_phase : int
        Phase-grid points over 360° (default 360, i.e. 1°).
    k_max : int
        Forbidden intervals kept per (ω, phase).
    pairs : {"none", "all", "boundary"}
        "none" (default): no pairs; tracking and stability bounds are searched
        along each phase's ray over every template point, in time linear in
        the template size, when the template is large enough for that to pay
        (:func:`spec_bound`, ``method="auto"``; exact up to rounding). "all":
        the quadratic-inequality method throughout, tracking by the union over
        every ordered plant pair, O(n²): the brute-force reference. "boundary":
        the same with pairs of the template boundary points only
        (:func:`template_boundary`), O(m²), an approximation: an interior sample
        can be nearer the critical point than every boundary sample.
    n_jobs : int
        joblib workers over frequencies (1 = serial).
    fine : bool
        Where the template spans less than two phase steps, compute the bounds
        on a finer phase grid too (``Bounds.fine``, :func:`fine_factors`).

    Returns
    -------
    Bounds

    Notes
    -----
    A spec that no controller can meet at a frequency (every magnitude
    forbidden at every phase, or a tracking band with upper < lower) is listed
    in ``Bounds.infeasible``; it is never silently dropped.
    """
    if pairs not in ("none", "all", "boundary"):
        raise ValueError("pairs must be 'none', 'all' or 'boundary'")
    if n_phase < 8:
        raise ValueError("n_phase must be at least 8")
    tpl = templates if templates is not None else compute_templates(problem)
    omega = tpl.omega
    phase = -360.0 + 360.0 * np.arange(n_phase) / n_phase
    specs = problem.specs
    rel_all = tpl.relative()
    p_abs_all = np.abs(tpl.response)
    p0_all = np.abs(tpl.nominal)
    factors = fine_factors(rel_all, n_phase) if fine else np.ones(omega.size, dtype=int)
    # general and margins specs: (A, B/P0, C, D/P0) of every template plant
    general = {}
    for s in specs:
        if s.is_general:
            a_, b_, c_, d_ = s.terms.at(problem.plant, tpl.parameters, omega, tpl.response)
            with np.errstate(divide="ignore", invalid="ignore"):
                general[s.name] = (a_, b_ / tpl.nominal[None, :], c_, d_ / tpl.nominal[None, :])

    def one_frequency(j: int):
        rel = rel_all[:, j]
        rows = None
        if any(s.kind == "tracking" and s.active(omega[j]) for s in specs):
            rows = template_boundary(rel) if pairs == "boundary" else None
        r = int(factors[j])
        grid = phase if r == 1 else -360.0 + 360.0 * np.arange(n_phase * r) / (n_phase * r)
        out = []
        for s in specs:
            if not s.active(omega[j]):
                out.append(None)
                continue
            terms = tuple(t[:, j] for t in general[s.name]) if s.is_general else None
            out.append(spec_bound(s, rel, p_abs_all[:, j], float(p0_all[j]), float(omega[j]),
                                  grid, k_max=k_max, pair_rows=rows,
                                  method="auto" if pairs == "none" else "quadratic",
                                  general=terms))
        return out

    if n_jobs == 1 or omega.size == 1:
        results = [one_frequency(j) for j in range(omega.size)]
    else:
        from joblib import Parallel, delayed

        results = Parallel(n_jobs=n_jobs, prefer="threads")(
            delayed(one_frequency)(j) for j in range(omega.size))

    n_spec = len(specs)
    spec_forbidden = np.full((n_spec, omega.size, n_phase, k_max, 2), np.nan)
    active = np.zeros((n_spec, omega.size), dtype=bool)
    fine_tables: list[np.ndarray | None] = [None] * omega.size
    for j, per in enumerate(results):
        r = int(factors[j])
        for s_idx, table in enumerate(per):
            if table is not None:
                spec_forbidden[s_idx, j] = table[::r]
                active[s_idx, j] = True
        if r > 1:
            tables = [t for t in per if t is not None]
            fine_tables[j] = union_rows(tables, k_max) if tables else \
                np.full((n_phase * r, k_max, 2), np.nan)
    combined = np.full((omega.size, n_phase, k_max, 2), np.nan)
    for j in range(omega.size):
        if fine_tables[j] is not None:
            combined[j] = fine_tables[j][::int(factors[j])]
            continue
        tables = [spec_forbidden[s, j] for s in range(n_spec) if active[s, j]]
        if tables:
            combined[j] = union_rows(tables, k_max)
    infeasible = _infeasibility(problem, omega, spec_forbidden, active, combined)
    return Bounds(omega=omega, phase_deg=phase, forbidden=combined,
                  spec_names=tuple(s.name for s in specs), spec_forbidden=spec_forbidden,
                  spec_active=active, infeasible=tuple(infeasible),
                  nominal_response=tpl.nominal.copy(), sampling=tpl.sampling,
                  fine=tuple(fine_tables) if any(t is not None for t in fine_tables) else ())


def _covers_everything(table: np.ndarray) -> np.ndarray:
    """(n_phase, k, 2) -> bool (n_phase,): one interval spans (−inf, +inf)."""
    lo = table[..., 0]
    hi = table[..., 1]
    return np.any((lo == -np.inf) & (hi == np.inf), axis=-1)


def _infeasibility(problem: Problem, omega: np.ndarray, spec_forbidden: np.ndarray,
                   active: np.ndarray, combined: np.ndarray) -> list[Infeasibility]:
    out = []
    for s_idx, spec in enumerate(problem.specs):
        for j, w in enumerate(omega):
            if not active[s_idx, j]:
                continue
            if spec.kind == "tracking":
                up = float(spec.upper_mag(w))
                lo = float(spec.lower_mag(w))
                if up < lo:
                    out.append(Infeasibility(spec.name, float(w),
                                             f"upper bound {20 * np.log10(up):.2f} dB is below "
                                             f"lower bound {20 * np.log10(lo):.2f} dB"))
                    continue
            if np.all(_covers_everything(spec_forbidden[s_idx, j])):
                out.append(Infeasibility(spec.name, float(w),
                                         "every loop magnitude is forbidden at every phase"))
    names_blocked = {(i.spec, i.omega) for i in out}
    for j, w in enumerate(omega):
        if np.all(_covers_everything(combined[j])) and \
                not any(o == float(w) for _, o in names_blocked):
            out.append(Infeasibility("all specs", float(w),
                                     "the specs together forbid every loop magnitude at every "
                                     "phase"))
    return out

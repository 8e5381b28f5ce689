"""The dense check's pass over the plants: every spec's closed-loop magnitude for
every verified plant on the check grid, reduced to what the certificate keeps.

The plants go in chunks of about 400,000 plant-frequency pairs. Chunks are
independent, so with ``n_jobs`` other than 1 they run on threads (numpy releases
the GIL in its array loops, and every chunk's work is whole-array arithmetic);
their results are then folded in chunk order, so a tie between plants goes to
the first row exactly as in one pass. A family evaluated by calling Python code
per plant (:class:`~qftsynth.model.plant.CallablePlant`) keeps one pass and its
own worker processes instead.

Takes: Problem, parameter rows, the check grid, G and F.  Returns: :class:`Sweep`.
"""

from __future__ import annotations

import os
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass

import numpy as np

from ..lti.tf import ZPK
from ..model.margins import LoopMargins, loop_margins, margin_grid
from ..model.plant import CallablePlant
from ..model.problem import Problem
from .closedloop import closed_loop_magnitudes, spec_keys, spec_ratio, with_general

__all__ = ["Sweep", "sweep_plants", "join_margins"]

_PAIRS_PER_CHUNK = 400_000
_MAX_THREADS = 4


@dataclass(frozen=True)
class Sweep:
    """What one pass over the plants keeps, per spec (by name) and check frequency:
    the worst excess [dB] and its plant's row, the envelope of the constrained
    magnitude, the curves of the kept plants (their rows in ``curve_rows``), the
    margins' parts; and |T|'s largest and smallest over the plants with their rows
    (the tracking spread)."""

    worst: dict[str, np.ndarray]
    worst_idx: dict[str, np.ndarray]
    env_max: dict[str, np.ndarray]
    env_min: dict[str, np.ndarray]
    curves: dict[str, np.ndarray]
    curve_rows: list
    margin_parts: dict[str, list[LoopMargins]]
    t_max: np.ndarray
    t_min: np.ndarray
    t_rows: np.ndarray


@dataclass(frozen=True)
class _Part:
    """One chunk's reductions (rows counted from the chunk's first row + ``start``)."""

    start: int
    per_spec: dict  # name -> (worst dB, its row, max, min, kept curves)
    margins: dict  # name -> LoopMargins
    keep_rows: np.ndarray
    t_hi: np.ndarray  # |T| at the chunk's argmax row per frequency, and that row
    t_hi_row: np.ndarray
    t_lo: np.ndarray
    t_lo_row: np.ndarray
    t_max: np.ndarray  # the column maxima and minima as numpy reduces them (NaN kept)
    t_min: np.ndarray


@dataclass(frozen=True)
class _Inputs:
    problem: Problem
    values: np.ndarray
    omega: np.ndarray
    g: ZPK
    gn: np.ndarray
    gd: np.ndarray
    fr: np.ndarray | None
    keys: tuple
    keep: np.ndarray
    n_jobs: int


def sweep_plants(problem: Problem, values: np.ndarray, nominal_index: int,
                 omega: np.ndarray, g: ZPK, f: ZPK | None, keep_curves: int,
                 n_jobs: int) -> Sweep:
    """Every spec's closed-loop magnitude for every plant on ``omega``, in chunks of
    plants, kept as :class:`Sweep` (the curves of ``keep_curves`` seeded random
    plants and the nominal one)."""
    n = values.shape[0]
    rng = np.random.default_rng(0)
    keep = np.unique(np.concatenate([[nominal_index],
                                     rng.choice(n, size=min(n, keep_curves), replace=False)]))
    gn, gd = g.num_den_at(1j * omega)
    fr = f.freqresp(omega) if f is not None else None
    step_rows = max(1, _PAIRS_PER_CHUNK // max(1, omega.size))
    spans = [(start, min(n, start + step_rows)) for start in range(0, n, step_rows)]
    threads = _threads(problem, n_jobs, len(spans))
    inputs = _Inputs(problem, values, omega, g, gn, gd, fr, spec_keys(problem.specs), keep,
                     1 if threads > 1 else n_jobs)
    if threads > 1:
        with ThreadPoolExecutor(max_workers=threads) as pool:
            parts = list(pool.map(lambda span: _chunk(inputs, *span), spans))
    else:
        parts = [_chunk(inputs, *span) for span in spans]
    return _fold(problem, omega.size, parts)


def _threads(problem: Problem, n_jobs: int, n_chunks: int) -> int:
    if n_jobs == 1 or n_chunks < 2 or isinstance(problem.plant, CallablePlant):
        return 1
    cores = os.cpu_count() or 1
    wanted = cores if n_jobs is None or n_jobs < 0 else n_jobs
    return max(1, min(wanted, cores, n_chunks, _MAX_THREADS))


def _chunk(inp: _Inputs, start: int, stop: int) -> _Part:
    problem, omega = inp.problem, inp.omega
    rows = inp.values[start:stop]
    resp = problem.plant.response(rows, omega, n_jobs=inp.n_jobs)
    mags = closed_loop_magnitudes(resp.num, resp.den, inp.gn[None, :], inp.gd[None, :],
                                  inp.keys)
    with_general(mags, problem.specs, problem, rows, omega, resp.num, resp.den,
                 inp.gn[None, :], inp.gd[None, :])
    margins = {sp.name: chunk_margins(problem, sp, inp.g, rows, omega, resp, inp.n_jobs)
               for sp in problem.specs if sp.kind == "margins"}
    t = mags["T"]
    finite = ~np.isnan(t)
    hi = np.argmax(np.where(finite, t, -np.inf), axis=0)
    lo = np.argmin(np.where(finite, t, np.inf), axis=0)
    cols = np.arange(omega.size)
    local_keep = inp.keep[(inp.keep >= start) & (inp.keep < stop)] - start
    per_spec = {}
    for sp in problem.specs:
        # (the worst plant by the ratio: the logarithm of the maxima only)
        mag, ratio = spec_ratio(sp, mags, inp.fr, omega)
        idx = np.argmax(ratio, axis=0)
        with np.errstate(divide="ignore"):
            val = 20.0 * np.log10(ratio[idx, cols])
        val = np.where(sp.active(omega), val, -np.inf)
        per_spec[sp.name] = (val, idx + start, mag.max(axis=0), mag.min(axis=0),
                             mag[local_keep])
    return _Part(start, per_spec, margins, local_keep + start, t[hi, cols], hi + start,
                 t[lo, cols], lo + start, t.max(axis=0), t.min(axis=0))


def _fold(problem: Problem, n_freq: int, parts: list[_Part]) -> Sweep:
    """The chunks' reductions in chunk order (a later chunk replaces only where it is
    strictly worse, as one pass over the rows would)."""
    specs = problem.specs
    worst = {sp.name: np.full(n_freq, -np.inf) for sp in specs}
    worst_idx = {sp.name: np.zeros(n_freq, dtype=int) for sp in specs}
    env_max = {sp.name: np.full(n_freq, -np.inf) for sp in specs}
    env_min = {sp.name: np.full(n_freq, np.inf) for sp in specs}
    curves = {sp.name: [] for sp in specs}
    margin_parts: dict[str, list[LoopMargins]] = {sp.name: [] for sp in specs
                                                  if sp.kind == "margins"}
    t_max = np.full(n_freq, -np.inf)
    t_min = np.full(n_freq, np.inf)
    t_rows = np.zeros((2, n_freq), dtype=int)  # the plants of t_max and t_min
    curve_rows: list = []
    for part in parts:
        t_rows[0] = np.where(part.t_hi > t_max, part.t_hi_row, t_rows[0])
        t_rows[1] = np.where(part.t_lo < t_min, part.t_lo_row, t_rows[1])
        t_max = np.fmax(t_max, part.t_max)
        t_min = np.fmin(t_min, part.t_min)
        curve_rows.extend(part.keep_rows)
        for name, lm in part.margins.items():
            margin_parts[name].append(lm)
        for name, (val, idx, hi, lo, kept) in part.per_spec.items():
            better = val > worst[name]
            worst[name] = np.where(better, val, worst[name])
            worst_idx[name] = np.where(better, idx, worst_idx[name])
            env_max[name] = np.fmax(env_max[name], hi)
            env_min[name] = np.fmin(env_min[name], lo)
            curves[name].append(kept)
    joined = {k: np.concatenate(v, axis=0) if v else np.zeros((0, n_freq))
              for k, v in curves.items()}
    return Sweep(worst, worst_idx, env_max, env_min, joined, curve_rows, margin_parts,
                 t_max, t_min, t_rows)


def chunk_margins(problem: Problem, spec, g: ZPK, values: np.ndarray, omega: np.ndarray,
                  resp, n_jobs: int) -> LoopMargins:
    """Margins of a chunk of rows from L on :func:`qftsynth.model.margins.margin_grid`."""
    inside, extra = margin_grid(omega, spec)
    w = np.concatenate([omega[inside], extra])
    order = np.argsort(w)
    with np.errstate(divide="ignore", invalid="ignore"):
        p = resp.num[:, inside] / resp.den[:, inside]
        if extra.size:
            r2 = problem.plant.response(values, extra, n_jobs=n_jobs)
            p = np.concatenate([p, r2.num / r2.den], axis=1)
        loop = p[:, order] * g.freqresp(w[order])[None, :]
    return loop_margins(problem, g, values, w[order], loop)


def join_margins(parts: list[LoopMargins]) -> LoopMargins:
    """The chunks' margins as one :class:`LoopMargins` (rows in chunk order)."""
    return LoopMargins(*(np.concatenate([getattr(p, f) for p in parts])
                         for f in ("gain_margin_db", "gain_omega", "phase_margin_deg",
                                   "phase_omega")))

"""The multi-loop closed loop itself: its frequency responses and its state space.

For a MIMO problem (G = diag(g_i), F = diag(f_i), negative unity feedback):
S = (I + P·G)⁻¹, T = P·G·S, S·P, G·S and T·F, batched over plants and
frequencies on (…, n, n) stacks (:mod:`qftsynth.lti.smallmat`: the adjugate over
the determinant for n ≤ 3, LU above; NaN where I + P·G is singular);
L_i = 1/s_ii − 1,
the i-th loop with every other loop closed. For a cascade (u = g2·(g1·(r −
y_outer) − y_inner)): the outer output's sensitivity, input disturbance,
effort and tracking, and each loop's |L/(1 + L)| with the other loop closed.

The state space: a minimal realization of each plant sample
(:meth:`qftsynth.model.mimo.MatrixPlant.realization`, delays by the Padé order
of the SISO check) in feedback with a realization of the controllers
(:func:`qftsynth.model.statespace.realize_zpk` per loop). The closed loop's
poles are the eigenvalues of its state matrix, its step responses come from
the same matrices: no determinant of a polynomial matrix is formed.

Takes: a MultiLoopProblem, a MultiDesign, parameter rows, frequencies.
Returns: complex arrays, BatchSS stacks.
"""

from __future__ import annotations

import numpy as np

from ..lti.smallmat import inv_small
from ..lti.tf import ZPK
from ..model.design import MultiDesign
from ..model.multiloop import LoopSpec, MultiLoopProblem
from ..model.statespace import BatchSS, realize_zpk, series
from .closedloop import PADE_ORDER, SPEC_KEY, largest_real_part, spec_ratio
from .mlcertificate import LoopStability

__all__ = ["closed_loop_matrices", "loop_transfers", "controller_responses",
           "prefilter_responses", "controller_system", "prefilter_system", "feedback",
           "closed_loops", "CascadeMatrices", "signal_names", "with_prefilter", "entry_ratio",
           "spec_matrices", "multiloop_stability", "closed_loop_poles"]

#: the keys of a cascade's closed-loop quantities (each shape (m, n_freq, 1, 1))
CascadeMatrices = ("S", "SP", "GS", "TF", "T:outer", "T:inner", "T:outer:open",
                   "T:inner:open")


def controller_responses(design: MultiDesign, omega: np.ndarray) -> np.ndarray:
    """g_i(jω) of every loop, shape (n_loops, n_freq)."""
    return np.stack([g.freqresp(omega) for g in design.controllers])


def prefilter_responses(problem: MultiLoopProblem, design: MultiDesign, omega: np.ndarray
                        ) -> np.ndarray:
    """f_i(jω) of every reference, shape (n_refs, n_freq): the design's prefilter of each
    tracked loop, 1 elsewhere (and where the design has none: tracking with F = 1)."""
    n_refs = 1 if problem.cascade is not None else problem.n_loops
    out = np.ones((n_refs, np.size(omega)), complex)
    if design.prefilters is not None:
        for loop, f in zip(problem.tracking_loops, design.prefilters, strict=True):
            out[loop] = f.freqresp(omega)
    return out


def closed_loop_matrices(problem: MultiLoopProblem, p: np.ndarray, g: np.ndarray,
                         f: np.ndarray, keys: tuple[str, ...] | None = None
                         ) -> dict[str, np.ndarray]:
    """The closed-loop matrices of plants ``p`` (m, n_freq, n_out, n_in) with controllers
    ``g`` (n_loops, n_freq) and prefilters ``f`` (n_refs, n_freq).

    Returns
    -------
    dict of ndarray
        MIMO: ``S``, ``T``, ``SP``, ``GS``, ``TF``, each (m, n_freq, n, n) (those in
        ``keys``, default all). A cascade: :data:`CascadeMatrices`, each
        (m, n_freq, 1, 1). NaN where a plant is infinite (a pole exactly on the
        grid) or I + P·G is singular.
    """
    if problem.cascade is not None:
        return _cascade_matrices(problem, p, g, f)
    keys = keys or ("S", "T", "SP", "GS", "TF")
    n = p.shape[-1]
    gt = g.T  # (n_freq, n)
    pg = p * gt[None, :, None, :]
    eye = np.eye(n)
    with np.errstate(all="ignore"):
        finite = np.all(np.isfinite(pg), axis=(-2, -1))
        m = np.where(finite[..., None, None], pg, 0.0) + eye
        # (the adjugate for n ≤ 3: 2.5 and 1.5 times as fast as a LAPACK call per
        # matrix, benchmarks/bench_check_threads.py; LU above)
        s = inv_small(m)
        s = np.where(finite[..., None, None], s, np.nan)
        out = {"S": s}
        if {"T", "TF"} & set(keys):
            out["T"] = pg @ s
        if "TF" in keys:
            out["TF"] = out["T"] * f.T[None, :, None, :]
        if "SP" in keys:
            out["SP"] = s @ p
        if "GS" in keys:
            out["GS"] = gt[None, :, :, None] * s
    return {k: out[k] for k in keys}


def _cascade_matrices(problem: MultiLoopProblem, p: np.ndarray, g: np.ndarray,
                      f: np.ndarray) -> dict[str, np.ndarray]:
    inner, outer = problem.cascade.inner, problem.cascade.outer
    pi, po = p[..., inner, 0], p[..., outer, 0]
    g1, g2 = g[0][None, :], g[1][None, :]
    with np.errstate(all="ignore"):
        inv = 1.0 / (1.0 + g2 * pi + g1 * g2 * po)
        out = {"S": (1.0 + g2 * pi) * inv, "SP": po * inv, "GS": g1 * g2 * inv,
               "TF": f[0][None, :] * g1 * g2 * po * inv, "T:outer": g1 * g2 * po * inv,
               "T:inner": g2 * pi * inv,
               "T:outer:open": g1 * g2 * po / (1.0 + g1 * g2 * po),
               "T:inner:open": g2 * pi / (1.0 + g2 * pi)}
    return {k: v[..., None, None] for k, v in out.items()}


def loop_transfers(problem: MultiLoopProblem, p: np.ndarray, g: np.ndarray,
                   s: np.ndarray | None = None) -> np.ndarray:
    """L_i(jω) of every loop with every other loop closed, shape (m, n_freq, n_loops):
    MIMO 1/s_ii − 1 (``s`` the sensitivity matrices, computed when not given); a
    cascade's outer g1·g2·p_outer/(1 + g2·p_inner) and inner g2·p_inner/(1 +
    g1·g2·p_outer)."""
    with np.errstate(all="ignore"):
        if problem.cascade is not None:
            pi = p[..., problem.cascade.inner, 0]
            po = p[..., problem.cascade.outer, 0]
            g1, g2 = g[0][None, :], g[1][None, :]
            return np.stack([g1 * g2 * po / (1.0 + g2 * pi),
                             g2 * pi / (1.0 + g1 * g2 * po)], axis=-1)
        if s is None:
            f = np.ones((problem.n_loops, g.shape[1]), complex)
            s = closed_loop_matrices(problem, p, g, f, ("S",))["S"]
        diag = np.diagonal(s, axis1=-2, axis2=-1)
        return 1.0 / diag - 1.0


# -- the entries of the specs --------------------------------------------------------

def spec_matrices(problem: MultiLoopProblem) -> tuple[str, ...]:
    """The closed-loop quantities the specs read (:func:`closed_loop_matrices` keys),
    S always (the loops L_i come from it)."""
    keys = ["S"]
    for sp in problem.specs:
        keys.append(_base_matrix(problem, sp))
    return tuple(dict.fromkeys(keys))


def _base_matrix(problem: MultiLoopProblem, sp: LoopSpec) -> str:
    """The quantity a spec's excess is read from: tracking compares |T_ii|·|f_i| (the
    SISO form), every other kind its own matrix."""
    if sp.kind == "tracking":
        return "T:outer" if problem.cascade is not None else "T"
    return sp.matrix


def entry_ratio(problem: MultiLoopProblem, sp: LoopSpec, entry: tuple[int, int] | None,
                mats: dict[str, np.ndarray], f: np.ndarray, omega: np.ndarray
                ) -> tuple[np.ndarray, np.ndarray]:
    """(|entry|, its excess as a ratio) of one spec entry, each shape (m, n_freq), by
    :func:`qftsynth.analysis.closedloop.spec_ratio` (0 outside the band, inf where
    undefined). ``f`` (n_refs, n_freq) is F(jω) of each reference."""
    i, j = entry if entry is not None else (0, 0)
    x = mats[_base_matrix(problem, sp)][..., i, j]
    if sp.kind == "tracking":
        return spec_ratio(sp.spec, {"T": np.abs(x)}, f[i if entry is not None else 0], omega)
    return spec_ratio(sp.spec, {SPEC_KEY[sp.spec.kind]: np.abs(x)}, None, omega)


# -- the state space -----------------------------------------------------------------

def _block_diagonal(systems: list[BatchSS]) -> BatchSS:
    """One-row systems side by side (block-diagonal A, B, C, D)."""
    ns = [s.n_states for s in systems]
    ni = [s.b.shape[2] for s in systems]
    no = [s.c.shape[1] for s in systems]
    a = np.zeros((1, sum(ns), sum(ns)))
    b = np.zeros((1, sum(ns), sum(ni)))
    c = np.zeros((1, sum(no), sum(ns)))
    d = np.zeros((1, sum(no), sum(ni)))
    x = i = o = 0
    for sys, kx, ki, ko in zip(systems, ns, ni, no, strict=True):
        a[0, x:x + kx, x:x + kx] = sys.a[0]
        b[0, x:x + kx, i:i + ki] = sys.b[0]
        c[0, o:o + ko, x:x + kx] = sys.c[0]
        d[0, o:o + ko, i:i + ki] = sys.d[0]
        x, i, o = x + kx, i + ki, o + ko
    return BatchSS(a, b, c, d)


def controller_system(problem: MultiLoopProblem, design: MultiDesign) -> BatchSS:
    """The controller as one system with inputs [r; y] and output u (one row).

    MIMO: u = G (r − y), G = diag(g_i): inputs r (n), y (n); outputs u (n).
    Cascade: u = g2·(g1·(r − y_outer) − y_inner): inputs r, then y in the plant's
    row order; output u. Every g_i proper (realized as a cascade of sections)."""
    parts = [realize_zpk(g) for g in design.controllers]
    if problem.cascade is None:
        gs = _block_diagonal(parts)
        return BatchSS(gs.a, np.concatenate([gs.b, -gs.b], axis=2), gs.c,
                       np.concatenate([gs.d, -gs.d], axis=2))
    g1, g2 = parts
    a1, b1, c1, d1 = (x[0] for x in (g1.a, g1.b, g1.c, g1.d))
    a2, b2, c2, d2 = (x[0] for x in (g2.a, g2.b, g2.c, g2.d))
    n1, n2 = a1.shape[0], a2.shape[0]
    a = np.zeros((n1 + n2, n1 + n2))
    a[:n1, :n1] = a1
    a[n1:, :n1] = b2 @ c1
    a[n1:, n1:] = a2
    # the inputs (r, y_row0, y_row1); e = r − y_outer, v = C1 x1 + D1 e, u = C2 x2 + D2 (v − y_in)
    b_e = np.concatenate([b1, b2 @ d1])
    b_in = np.concatenate([np.zeros((n1, 1)), -b2])
    c = np.concatenate([d2 @ c1, c2], axis=1)
    d_e, d_in = d2 @ d1, -d2
    y_cols = [None, None]
    y_cols[problem.cascade.outer] = (-b_e, -d_e)
    y_cols[problem.cascade.inner] = (b_in, d_in)
    b = np.concatenate([b_e, y_cols[0][0], y_cols[1][0]], axis=1)
    d = np.concatenate([d_e, y_cols[0][1], y_cols[1][1]], axis=1)
    return BatchSS(a[None], b[None], c[None], d[None])


def prefilter_system(problem: MultiLoopProblem, design: MultiDesign) -> BatchSS | None:
    """F = diag(f_i) on the references (1 where a reference has none), one row; None
    when the design has no prefilter."""
    if design.prefilters is None:
        return None
    n_refs = 1 if problem.cascade is not None else problem.n_loops
    fs = [ZPK.constant(1.0)] * n_refs
    for loop, f in zip(problem.tracking_loops, design.prefilters, strict=True):
        fs[loop] = f
    return _block_diagonal([realize_zpk(f) for f in fs])


def feedback(plant: BatchSS, controller: BatchSS, n_r: int) -> tuple[BatchSS, np.ndarray]:
    """Close u = K_r r + K_y y around the plant rows (negative feedback is in K_y).

    Parameters
    ----------
    plant : BatchSS, y = P (u + d_in) + d_out, n_u inputs, n_y outputs
    controller : BatchSS of one row (broadcast), inputs [r (n_r); y (n_y)], outputs u
    n_r : int

    Returns
    -------
    closed : BatchSS with inputs [r; d_out; d_in] and outputs [y; u]
    well_posed : (n,) bool, I − D_y·D_p invertible (otherwise the row is NaN)
    """
    n = plant.n
    ap, bp, cp, dp = plant.a, plant.b, plant.c, plant.d
    ac, bc, cc, dc = (np.broadcast_to(x, (n,) + x.shape[1:]) for x in
                      (controller.a, controller.b, controller.c, controller.d))
    n_u, n_y = bp.shape[2], cp.shape[1]
    npx, ncx = ap.shape[1], ac.shape[1]
    bcr, bcy = bc[:, :, :n_r], bc[:, :, n_r:]
    dcr, dcy = dc[:, :, :n_r], dc[:, :, n_r:]
    q = np.eye(n_u)[None] - dcy @ dp
    well = np.abs(np.linalg.det(q)) > 1e-12
    m = np.linalg.inv(np.where(well[:, None, None], q, np.eye(n_u)[None]))
    zeros = np.zeros
    cu = m @ np.concatenate([dcy @ cp, cc], axis=2)
    du = m @ np.concatenate([dcr, dcy, dcy @ dp], axis=2)
    cy = np.concatenate([cp, zeros((n, n_y, ncx))], axis=2) + dp @ cu
    dy = np.concatenate([zeros((n, n_y, n_r)), np.broadcast_to(np.eye(n_y), (n, n_y, n_y)),
                         dp], axis=2) + dp @ du
    bp_full = np.concatenate([bp, zeros((n, ncx, n_u))], axis=1)
    a = np.zeros((n, npx + ncx, npx + ncx))
    a[:, :npx, :npx] = ap
    a[:, npx:, npx:] = ac
    a += bp_full @ cu
    a[:, npx:, :] += bcy @ cy
    b = bp_full @ du
    b[:, :npx, n_r + n_y:] += bp
    b[:, npx:, :] += bcy @ dy
    b[:, npx:, :n_r] += bcr
    c = np.concatenate([cy, cu], axis=1)
    d = np.concatenate([dy, du], axis=1)
    bad = ~well
    for x in (a, b, c, d):
        x[bad] = np.nan
    return BatchSS(a, b, c, d), well


def closed_loops(problem: MultiLoopProblem, design: MultiDesign, values: np.ndarray
                 ) -> list[tuple[np.ndarray, BatchSS, np.ndarray]]:
    """The closed loops of the rows ``values`` (n, n_parameters), grouped by state
    count: (rows, closed-loop BatchSS with inputs [r; d_out; d_in] and outputs [y; u],
    well-posed mask)."""
    k = controller_system(problem, design)
    n_r = 1 if problem.cascade is not None else problem.n_loops
    out = []
    for rows, plant in problem.plant.realization(values, PADE_ORDER):
        closed, well = feedback(plant, k, n_r)
        out.append((rows, closed, well))
    return out


def signal_names(problem: MultiLoopProblem) -> tuple[list[str], list[str], list[str]]:
    """(inputs, outputs, the group of each input: "r", "d_out" or "d_in") of
    :func:`closed_loops`' systems, for tables and figures."""
    if problem.cascade is None:
        n = problem.n_loops
        ins = [f"r{i + 1}" for i in range(n)] + [f"d_out{i + 1}" for i in range(n)] + \
            [f"d_in{i + 1}" for i in range(n)]
        outs = [f"y{i + 1}" for i in range(n)] + [f"u{i + 1}" for i in range(n)]
        return ins, outs, ["r"] * n + ["d_out"] * n + ["d_in"] * n
    rows = ["", ""]
    rows[problem.cascade.inner], rows[problem.cascade.outer] = "inner", "outer"
    ins = ["r"] + [f"d_{r}" for r in rows] + ["d_in"]
    outs = [f"y_{r}" for r in rows] + ["u"]
    return ins, outs, ["r", "d_out", "d_out", "d_in"]


def with_prefilter(closed: BatchSS, prefilter: BatchSS | None, n_r: int) -> BatchSS:
    """The closed loop with F in series on its first ``n_r`` inputs (the references)."""
    if prefilter is None:
        return closed
    n_in = closed.b.shape[2]
    fa, fb, fc, fd = prefilter.a[0], prefilter.b[0], prefilter.c[0], prefilter.d[0]
    nf = fa.shape[0]
    a = fa.copy()
    b = np.zeros((nf, n_in))
    b[:, :n_r] = fb
    c = np.zeros((n_in, nf))
    c[:n_r] = fc
    d = np.eye(n_in)
    d[:n_r, :n_r] = fd
    return series(BatchSS(a[None], b[None], c[None], d[None]), closed)


def closed_loop_poles(problem: MultiLoopProblem, design: MultiDesign, values: np.ndarray
                      ) -> tuple[list[np.ndarray], np.ndarray]:
    """Every row's closed-loop eigenvalues (inf for an ill-posed loop) and state count."""
    n = values.shape[0]
    poles: list[np.ndarray] = [np.zeros(0, complex)] * n
    states = np.zeros(n, dtype=int)
    for rows, closed, well in closed_loops(problem, design, values):
        ev = np.linalg.eigvals(np.where(well[:, None, None], closed.a, 0.0)) \
            if closed.n_states else np.zeros((rows.size, 0), complex)
        for k, r in enumerate(rows):
            poles[r] = ev[k] if well[k] else np.full(1, np.inf + 0j)
        states[rows] = closed.n_states
    return poles, states


def multiloop_stability(problem: MultiLoopProblem, design: MultiDesign, values: np.ndarray,
                        poles: tuple[list[np.ndarray], np.ndarray] | None = None
                        ) -> LoopStability:
    """Every row's stability from its closed-loop eigenvalues (the multi-loop state
    matrix; ``poles`` of :func:`closed_loop_poles` when computed already)."""
    ev, states = poles if poles is not None else closed_loop_poles(problem, design, values)
    max_real = largest_real_part(ev)
    delayed = np.any(problem.plant.delays(values) > 0)
    note = ("eigenvalues of the multi-loop closed-loop state matrix (a minimal realization of "
            "each plant" + (", delays as Padé approximants of order "
                            f"{PADE_ORDER}" if delayed else "")
            + f", and of each controller): {int(states.min())}"
            + (f"–{int(states.max())}" if states.max() > states.min() else "") + " states")
    unstable = np.flatnonzero(~(max_real < 0.0))
    return LoopStability(max_real, unstable, states, note)

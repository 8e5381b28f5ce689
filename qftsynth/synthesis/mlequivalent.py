"""One loop of a multi-loop problem as a SISO plant family: its equivalent plant, and
the terms that turn every closed-loop entry into a bound on that loop.

With G = diag(g_1 … g_n), the loops already designed closed (their g fixed), loop k
open and every other loop either open (g = 0) or at infinite gain (g = ∞):

    S_o = (I + P·G_o)⁻¹,  R_o = G_o·S_o

(the infinite loops as limits: with S_F of the finite loops alone and W = (S_F·P)_JJ
over the infinite loops J, S_o = S_F − (S_F·P)_{:,J}·W⁻¹·(S_F)_{J,:} and the rows J
of R_o are W⁻¹·(S_F)_{J,:}). Closing loop k with g (Sherman–Morrison):

    S(g) = S_o − g·u·vᵀ/(1 + q·g),  u = S_o·P·e_k,  vᵀ = e_kᵀ·S_o,  q = (S_o·P)_kk

q is loop k's equivalent plant in that context (for a 2×2 plant with loop 1 closed,
q = p22 − p12·p21·g1/(1 + p11·g1)), and every entry of every closed-loop matrix is
(A + B·g)/(1 + q·g) exactly, per plant and frequency:

====  ===================  ==============================================
S     A = S_o              B = q·S_o − u·vᵀ
T     A = I − S_o          B = q·I − B_S
S·P   A = S_o·P            B = q·S_o·P − u·(vᵀ·P)
G·S   A = R_o              B = q·R_o + (e_k − R_o·P·e_k)·vᵀ
T·F   T's column j times f_j
====  ===================  ==============================================

For a loop designed before others (Horowitz's sequential design), the entries of
its own row also follow from the rows of the loops not yet designed, through the
inverse Π = P_e⁻¹ of the plant P_e those loops see (the designed loops closed):
(Π + G)·S = Π and (Π + G)·S·P = I give, row k,

    x_kj = q_∞·(c_kj − Σ_{l≠k} π_kl·x_lj)/(1 + q_∞·g),  q_∞ = 1/π_kk,

c = Π for S, I for S·P: a bound on loop k alone once the other rows are bounded by
their own specs (:mod:`qftsynth.synthesis.mlspecs`).

:class:`EquivalentPlant` is the SISO family of loop k with the designed loops closed
and the others open (the plant whose closed loop the sequential stability theorem
asks to be stable): its response from these formulas, its state space from the
minimal realization of the plant matrix closed by the designed controllers, and
the sampled general-spec terms (:class:`qftsynth.model.general.FamilyTF` with
``sampled``) evaluated from the same cached per-chunk matrices.

Takes: a MatrixPlant, the loop, the designed controllers.  Returns: PlantFamily.

References
----------
Horowitz, I. (1979). Quantitative synthesis of uncertain multiple input-output
feedback system. Int. J. Control 30(1), 81-106.
Borghesani, C., Chait, Y., Yaniv, O. (2003). The QFT Frequency Domain Control
Design Toolbox for use with MATLAB, user's guide, example 15 (sequential design).
"""

from __future__ import annotations

import threading
from collections import OrderedDict
from collections.abc import Callable, Mapping
from dataclasses import dataclass

import numpy as np

from ..analysis.closedloop import PADE_ORDER
from ..analysis.mimoloop import feedback
from ..lti.minreal import minimal_batch
from ..lti.smallmat import inv_small, matmul_small
from ..lti.tf import ZPK
from ..model.general import known_names, plant_env
from ..model.mimo import MatrixPlant
from ..model.plant import PlantFamily, PlantResponse
from ..model.statespace import BatchSS, realize_zpk

__all__ = ["LoopContext", "LoopTerms", "Chunk", "EquivalentPlant", "base_matrices",
           "loop_terms", "inverse_terms", "padded_minimal", "MATRICES",
           "VALUE_CACHE_BYTES"]

#: the bytes of term values an EquivalentPlant keeps between calls (the dense check's
#: grid: 4001 plants × 2007 frequencies are 128 MB a term)
VALUE_CACHE_BYTES = 2 << 30
#: the closed-loop matrices whose entries have terms
MATRICES = ("S", "T", "SP", "GS", "TF")
# rows evaluated at a time at their own frequencies (each row's plant on the chunk's
# distinct frequencies)
_POINT_ROWS = 64


@dataclass(frozen=True)
class LoopContext:
    """Loop ``loop`` (zero-based) open, the loops ``closed`` closed by their designed
    controllers, the loops ``infinite`` at infinite gain, every other loop open."""

    loop: int
    closed: tuple[int, ...] = ()
    infinite: tuple[int, ...] = ()


def _diagonal(gains: Mapping[int, np.ndarray], loops, shape: tuple[int, int], n: int
              ) -> np.ndarray:
    """diag(g) as the (m, n_freq, n) stack of its diagonal (zero outside ``loops``)."""
    out = np.zeros(shape + (n,), complex)
    for loop in loops:
        out[..., loop] = np.broadcast_to(gains[loop], shape)
    return out


def base_matrices(p: np.ndarray, gains: Mapping[int, np.ndarray], ctx: LoopContext
                  ) -> tuple[np.ndarray, np.ndarray]:
    """(S_o, R_o = G_o·S_o) of the context, each (m, n_freq, n, n), for plants ``p``
    (m, n_freq, n, n) and controller responses ``gains`` (loop -> broadcastable to
    (m, n_freq))."""
    n = p.shape[-1]
    if not ctx.closed:
        return _open_matrices(p, tuple(ctx.infinite))
    diag = _diagonal(gains, ctx.closed, p.shape[:2], n)
    with np.errstate(all="ignore"):
        sf = _closed_sensitivity(p, diag)
        so = sf
        jj = list(ctx.infinite)
        if jj:
            sfp = matmul_small(sf, p)
            winv = inv_small(sfp[..., jj, :][..., :, jj], nan_where_singular=False)
            so = sf - matmul_small(matmul_small(sfp[..., :, jj], winv), sf[..., jj, :])
        r = diag[..., :, None] * so
        if jj:
            r[..., jj, :] = matmul_small(winv, sf[..., jj, :])
    return so, r


def _open_matrices(p: np.ndarray, jj: tuple[int, ...]) -> tuple[np.ndarray, np.ndarray]:
    """:func:`base_matrices` with no loop closed by a controller: S_F = I, so that
    S_F·P = P, S_o = I − P_:J·W⁻¹·I_J: and R_o = W⁻¹·I_J: on the loops J at infinite
    gain (W = P_JJ), S_o = I and R_o = 0 without them. The products with I are
    skipped; for finite P they are what :func:`base_matrices`' general form gives
    (a product with I adds only zeros)."""
    n = p.shape[-1]
    so = np.broadcast_to(np.eye(n, dtype=complex), p.shape).copy()
    r = np.zeros(p.shape, complex)
    if not jj:
        return so, r
    idx = list(jj)
    with np.errstate(all="ignore"):
        winv = inv_small(p[..., idx, :][..., :, idx], nan_where_singular=False)
        so[..., :, idx] -= matmul_small(p[..., :, idx], winv)
    for a, row in enumerate(idx):  # (R_o's rows J: W⁻¹ in the columns J, else 0)
        for b, col in enumerate(idx):
            r[..., row, col] = winv[..., a, b]
    return so, r


def _closed_sensitivity(p: np.ndarray, diag: np.ndarray) -> np.ndarray:
    """(I + P·G)⁻¹ for G = diag(``diag``), the identity when no loop is closed."""
    n = p.shape[-1]
    if not np.any(diag):
        return np.broadcast_to(np.eye(n, dtype=complex), p.shape).copy()
    return inv_small(np.eye(n) + p * diag[..., None, :], nan_where_singular=False)


class LoopTerms:
    """(A, B) of every entry of a context with loop k closed by g: X = (A + B·g)/(1 + q·g).

    Attributes
    ----------
    q : ndarray, shape (m, n_freq)
        Loop k's equivalent plant in the context.
    """

    def __init__(self, p: np.ndarray, so: np.ndarray, r: np.ndarray, k: int,
                 open_loops: bool = False) -> None:
        self.p, self.so, self.r, self.k = p, so, r, k
        # every other loop open: S_o = I and R_o = 0, so that the products below are
        # P's own rows and columns and zeros (for finite P what they would give)
        self._open = open_loops
        self._lazy: dict[str, np.ndarray] = {}
        with np.errstate(all="ignore"):
            self.u = p[..., :, k].copy() if open_loops else \
                matmul_small(so, p[..., :, k:k + 1])[..., 0]
        self.q = self.u[..., k]
        self.v = so[..., k, :]

    @property
    def sop(self) -> np.ndarray:
        if "sop" not in self._lazy:
            with np.errstate(all="ignore"):
                self._lazy["sop"] = self.p if self._open else matmul_small(self.so, self.p)
        return self._lazy["sop"]

    @property
    def vp(self) -> np.ndarray:
        if "vp" not in self._lazy:
            with np.errstate(all="ignore"):
                self._lazy["vp"] = self.p[..., self.k, :] if self._open else \
                    matmul_small(self.v[..., None, :], self.p)[..., 0, :]
        return self._lazy["vp"]

    @property
    def w(self) -> np.ndarray:
        if "w" not in self._lazy:
            with np.errstate(all="ignore"):
                self._lazy["w"] = np.zeros(self.p.shape[:-1], complex) if self._open else \
                    matmul_small(self.r, self.p[..., :, self.k:self.k + 1])[..., 0]
        return self._lazy["w"]

    def entry(self, matrix: str, i: int, j: int, f_j: np.ndarray | None = None
              ) -> tuple[np.ndarray, np.ndarray]:
        """(A, B) of entry (i, j) of ``matrix`` (:data:`MATRICES`), each (m, n_freq);
        ``f_j`` the prefilter of reference j for T·F (1 when None)."""
        q, k = self.q, self.k
        delta = 1.0 if i == j else 0.0
        with np.errstate(all="ignore"):
            if matrix in ("S", "T", "TF"):
                a = self.so[..., i, j]
                b = q * a - self.u[..., i] * self.v[..., j]
                if matrix != "S":
                    a, b = delta - a, q * delta - b
                if matrix == "TF" and f_j is not None:
                    a, b = a * f_j, b * f_j
                return a, b
            if matrix == "SP":
                a = self.sop[..., i, j]
                return a, q * a - self.u[..., i] * self.vp[..., j]
            if matrix == "GS":
                a = self.r[..., i, j]
                return a, q * a + ((1.0 if i == k else 0.0) - self.w[..., i]) * self.v[..., j]
        raise ValueError(f"unknown closed-loop matrix {matrix!r}")


def loop_terms(p: np.ndarray, gains: Mapping[int, np.ndarray], ctx: LoopContext
               ) -> LoopTerms:
    """The :class:`LoopTerms` of ``ctx`` for plants ``p`` (m, n_freq, n, n)."""
    so, r = base_matrices(p, gains, ctx)
    return LoopTerms(p, so, r, ctx.loop, open_loops=not ctx.closed and not ctx.infinite)


def inverse_terms(p: np.ndarray, gains: Mapping[int, np.ndarray], k: int,
                  closed: tuple[int, ...]) -> tuple[np.ndarray, dict[int, np.ndarray]]:
    """(q_∞, {l: π_kl}) of Horowitz's identity for loop k: Π the inverse of the plant
    P_e = (S_F·P) over the loops not in ``closed`` (those closed by their
    controllers), q_∞ = 1/π_kk; each (m, n_freq)."""
    n = p.shape[-1]
    rest = [i for i in range(n) if i not in closed]
    diag = _diagonal(gains, closed, p.shape[:2], n)
    with np.errstate(all="ignore"):
        pe = matmul_small(_closed_sensitivity(p, diag), p) if closed else p
        pi = inv_small(pe[..., rest, :][..., :, rest], nan_where_singular=False)
        row = rest.index(k)
        pik = {loop: pi[..., row, c] for c, loop in enumerate(rest)}
        return 1.0 / pik[k], pik


class Chunk:
    """The plant matrices of some parameter rows on a grid (or each row at its own
    frequency), the designed controllers' responses there, and the contexts' terms
    computed once (what a spec's sampled terms are read from).

    Attributes
    ----------
    p : ndarray, shape (m, n_freq, n, n)
    omega : ndarray, shape (1, n_freq) on a grid, (m, 1) at points [rad/s]
    gains : dict loop -> ndarray broadcastable to (m, n_freq)
    """

    def __init__(self, p: np.ndarray, omega: np.ndarray, gains: dict[int, np.ndarray],
                 prefilters: dict[int, np.ndarray]) -> None:
        self.p, self.omega, self.gains, self.prefilters = p, omega, gains, prefilters
        self._contexts: dict[LoopContext, LoopTerms] = {}
        self._inverse: dict[tuple, tuple] = {}

    def terms(self, ctx: LoopContext) -> LoopTerms:
        if ctx not in self._contexts:
            self._contexts[ctx] = loop_terms(self.p, self.gains, ctx)
        return self._contexts[ctx]

    def inverse(self, k: int, closed: tuple[int, ...]):
        key = (k, closed)
        if key not in self._inverse:
            self._inverse[key] = inverse_terms(self.p, self.gains, k, closed)
        return self._inverse[key]


#: a sampled term: the chunk -> its values (m, n_freq)
TermFunction = Callable[[Chunk], np.ndarray]


class EquivalentPlant(PlantFamily):
    """Loop k of a plant matrix with the designed loops closed and the others open, as
    a SISO family over the matrix's parameters.

    Parameters
    ----------
    plant : MatrixPlant
        n × n.
    loop : int
        k, zero-based.
    designed : mapping loop -> ZPK
        The controllers already designed (closed around their loops).
    terms : mapping name -> callable(Chunk) -> ndarray (m, n_freq)
        The sampled general-spec terms this family evaluates
        (:meth:`sampled_term`).
    prefilters : mapping loop -> ZPK, optional
        Designed prefilters (for T·F terms).
    label : str
        How reports name the family.

    Notes
    -----
    :meth:`response` is q of :class:`LoopTerms` in the context (designed closed,
    others open), with exact delays; :meth:`state_space` is the minimal realization
    of the channel u_k → y_k of the plant matrix's realization (delays as Padé
    approximants of :data:`qftsynth.analysis.closedloop.PADE_ORDER`) closed by the
    designed controllers, rows of a smaller minimal order padded with decoupled
    stable states (neither controllable nor observable) so that every row has one
    state count; :meth:`delays` is zero (the realization holds them).
    """

    def __init__(self, plant: MatrixPlant, loop: int, designed: Mapping[int, ZPK],
                 terms: Mapping[str, TermFunction] | None = None, *,
                 prefilters: Mapping[int, ZPK] | None = None, label: str = "") -> None:
        self.matrix = plant
        self.loop = int(loop)
        self.designed = dict(designed)
        self.terms = dict(terms or {})
        self.designed_prefilters = dict(prefilters or {})
        self.parameters = plant.parameters
        self.context = LoopContext(self.loop, tuple(sorted(self.designed)))
        self.label = label or f"loop {self.loop + 1}"
        first = plant.entries[0][0]
        self._known = known_names(first)
        self._first = first
        self._cache: OrderedDict = OrderedDict()
        self._lock = threading.Lock()
        self._values = _ValueCache(VALUE_CACHE_BYTES)
        self._realized: dict = {}

    def __getstate__(self) -> dict:
        # the caches stay in this process (a copy sent to a worker starts empty)
        state = dict(self.__dict__)
        state["_cache"] = OrderedDict()
        state["_values"] = _ValueCache(VALUE_CACHE_BYTES)
        state["_realized"] = {}
        del state["_lock"]
        return state

    def __setstate__(self, state: dict) -> None:
        self.__dict__.update(state)
        self._lock = threading.Lock()

    def _env(self, values: np.ndarray) -> dict[str, np.ndarray]:
        return plant_env(self._first, values, grid=False)

    # -- the chunks ------------------------------------------------------------------
    def chunk(self, values: np.ndarray, omega: np.ndarray, grid: bool = True) -> Chunk:
        """The :class:`Chunk` of rows ``values`` on ``omega`` (or row i at ω_i), kept for
        the calls that follow with the same rows and frequencies."""
        values = np.atleast_2d(np.asarray(values, dtype=float))
        omega = np.asarray(omega, dtype=float).reshape(-1)
        key = (grid, values.shape, values.tobytes(), omega.tobytes())
        with self._lock:  # (the dense check's chunks may run on threads)
            hit = self._cache.get(key)
            if hit is not None:
                self._cache.move_to_end(key)
                return hit
        if grid:
            p = self.matrix.response(values, omega)
            w = omega[None, :]
        else:
            p = self._points(values, omega)
            w = omega[:, None]
        gains = {k: g.freqresp(w.reshape(-1)).reshape(w.shape)
                 for k, g in self.designed.items()}
        pre = {k: f.freqresp(w.reshape(-1)).reshape(w.shape)
               for k, f in self.designed_prefilters.items()}
        out = Chunk(p, w, gains, pre)
        with self._lock:
            self._cache[key] = out
            while len(self._cache) > 3:
                self._cache.popitem(last=False)
        return out

    def _points(self, values: np.ndarray, omega: np.ndarray) -> np.ndarray:
        n = self.matrix.shape[0]
        out = np.empty((values.shape[0], 1, n, n), complex)
        for start in range(0, values.shape[0], _POINT_ROWS):
            sl = slice(start, start + _POINT_ROWS)
            w, inverse = np.unique(omega[sl], return_inverse=True)
            p = self.matrix.response(values[sl], w)
            out[sl, 0] = p[np.arange(inverse.size), inverse.reshape(-1)]
        return out

    # -- the family --------------------------------------------------------------------
    def response(self, values: np.ndarray, omega: np.ndarray, *, n_jobs: int = 1
                 ) -> PlantResponse:
        q = self._value(None, values, omega, True)
        return PlantResponse(np.array(q, dtype=complex), np.ones(q.shape, complex))

    def sampled_term(self, name: str, values: np.ndarray, omega: np.ndarray,
                     grid: bool) -> np.ndarray:
        """A registered term's values: (n, n_freq) on a grid, (n,) at points."""
        out = self._value(name, values, omega, grid)
        return out if grid else out[:, 0]

    def _value(self, name: str | None, values: np.ndarray, omega: np.ndarray,
               grid: bool) -> np.ndarray:
        """Term ``name`` (None: q) on the chunk of ``values`` and ``omega``, (m, n_freq),
        from the value cache when this family computed it before: the terms depend on
        the rows and frequencies only (the designed loops are fixed), and the dense
        check asks for the same rows and frequencies at every design it checks."""
        values = np.atleast_2d(np.asarray(values, dtype=float))
        omega = np.asarray(omega, dtype=float).reshape(-1)
        key = (name, grid, values.shape, values.tobytes(), omega.tobytes())
        hit = self._values.get(key) if grid else None
        if hit is not None:
            return hit
        chunk = self.chunk(values, omega, grid)
        out = chunk.terms(self.context).q if name is None else self.terms[name](chunk)
        out = np.array(np.broadcast_to(out, chunk.p.shape[:2]), dtype=complex)
        out.setflags(write=False)
        if grid:  # (points differ at every call: not kept)
            self._values.put(key, out)
        return out

    def release(self) -> None:
        """Drop the cached chunks, values and realizations (memory; they are computed
        again when asked for)."""
        self._cache.clear()
        self._values.clear()
        self._realized.clear()

    def polynomials(self, values: np.ndarray) -> None:
        return None

    def delays(self, values: np.ndarray) -> np.ndarray:
        return np.zeros(np.atleast_2d(values).shape[0])

    def validate(self, values: np.ndarray) -> None:
        self.matrix.validate(values)

    def state_space(self, values: np.ndarray
                    ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """(A, B, C, D) of q per row, minimal; the last rows asked for are kept (the
        dense check asks for the same verification plants at every design it checks,
        and q does not depend on this loop's g)."""
        values = np.atleast_2d(np.asarray(values, dtype=float))
        key = (values.shape, values.tobytes())
        with self._lock:
            hit = self._realized.get(key)
        if hit is not None:
            return tuple(m.copy() for m in hit)
        n = self.matrix.shape[0]
        k = self.loop
        controller = _controller(self.designed, n)
        found = []
        for rows, plant in self.matrix.realization(values, PADE_ORDER):
            closed, _ = feedback(plant, controller, n)
            found.append((rows, closed.channel(k, 2 * n + k)))
        out = padded_minimal(found, values.shape[0])
        with self._lock:
            if len(self._realized) >= 4:
                self._realized.pop(next(iter(self._realized)))
            self._realized[key] = tuple(m.copy() for m in out)
        return out

    def lti(self, values: np.ndarray):
        import control

        a, b, c, d = self.state_space(np.atleast_2d(values)[:1])
        return control.ss(a[0], b[0], c[0], d[0])


class _ValueCache:
    """Arrays by key, up to ``budget`` bytes; once full, nothing more is kept (the dense
    check sweeps the same chunks in the same order at every design, which a
    least-recently-used cache smaller than the sweep would never hit)."""

    def __init__(self, budget: int) -> None:
        self.budget = int(budget)
        self._items: OrderedDict = OrderedDict()
        self._bytes = 0
        self._lock = threading.Lock()

    def __getstate__(self) -> dict:
        state = dict(self.__dict__)
        del state["_lock"]
        return state

    def __setstate__(self, state: dict) -> None:
        self.__dict__.update(state)
        self._lock = threading.Lock()

    def get(self, key) -> np.ndarray | None:
        return self._items.get(key)

    def put(self, key, value: np.ndarray) -> None:
        with self._lock:
            if key not in self._items and self._bytes + value.nbytes <= self.budget:
                self._items[key] = value
                self._bytes += value.nbytes

    def clear(self) -> None:
        with self._lock:
            self._items.clear()
            self._bytes = 0


def padded_minimal(found: list[tuple[np.ndarray, BatchSS]], n: int
                   ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """(A, B, C, D) of n SISO rows, each the minimal realization of its system in
    ``found`` ((rows, stack) groups); rows of a smaller minimal order padded with
    decoupled stable states (neither controllable nor observable, at −max(1, |λ|max))
    so that every row has one state count."""
    parts = []
    for rows, sys in found:
        for sub, mats in minimal_batch(sys.a, sys.b, sys.c, sys.d):
            parts.append((rows[sub], mats))
    size = max(m[0].shape[1] for _, m in parts)
    a = np.zeros((n, size, size))
    b = np.zeros((n, size, 1))
    c = np.zeros((n, 1, size))
    d = np.zeros((n, 1, 1))
    for rows, (ar, br, cr, dr) in parts:
        m = ar.shape[1]
        a[rows, :m, :m], b[rows, :m], c[rows, :, :m], d[rows] = ar, br, cr, dr
        if m < size:
            scale = np.maximum(1.0, np.max(np.abs(np.linalg.eigvals(ar)), axis=1,
                                           initial=0.0)) if m else np.ones(rows.size)
            idx = np.arange(m, size)
            a[rows[:, None], idx[None, :], idx[None, :]] = -scale[:, None]
    return a, b, c, d


def _controller(designed: Mapping[int, ZPK], n: int) -> BatchSS:
    """u = G_D·(r − y) as one system with inputs [r (n); y (n)] and outputs u (n):
    the designed loops' controllers, zero on the others."""
    parts = [realize_zpk(designed[i]) if i in designed else
             BatchSS(np.zeros((1, 0, 0)), np.zeros((1, 0, 1)), np.zeros((1, 1, 0)),
                     np.zeros((1, 1, 1))) for i in range(n)]
    ns = [s.n_states for s in parts]
    a = np.zeros((1, sum(ns), sum(ns)))
    b = np.zeros((1, sum(ns), n))
    c = np.zeros((1, n, sum(ns)))
    d = np.zeros((1, n, n))
    x = 0
    for i, s in enumerate(parts):
        m = s.n_states
        a[0, x:x + m, x:x + m] = s.a[0]
        b[0, x:x + m, i] = s.b[0, :, 0]
        c[0, i, x:x + m] = s.c[0, 0]
        d[0, i, i] = s.d[0, 0, 0]
        x += m
    return BatchSS(a, np.concatenate([b, -b], axis=2), c, np.concatenate([d, -d], axis=2))

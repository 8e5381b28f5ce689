"""Loop shaping as a nonlinear program: the controller G(s).

Decision variables are log-scaled: log10 |gain|, log10 of each real root's
magnitude, log10 ωn and ζ of each complex pair; integrators are fixed. At
every design frequency the nominal loop L0(jω) = P0(jω)·G(jω) must sit at
least ``margin_db`` outside the forbidden region of the intersected bounds.
The forbidden region enters as a smooth field: the signed magnitude distance
to the forbidden set at each phase node (exact from the bound intervals, made
conservative by taking the worst value over neighbouring phase nodes), fitted
by casadi's 2-D B-spline. Nominal closed-loop stability is enforced with the
Routh conditions of the (frequency-scaled) characteristic polynomial and
re-checked exactly on the roots afterwards; plants found unstable during
verification get Routh conditions of their own. A measured plant (no
polynomials) has no Routh conditions: its closed loop is checked afterwards
by the Nyquist criterion on its measured frequencies
(:class:`~qftsynth.lti.nyquist.NyquistPlant`), and starts are picked among
Nyquist-stable gains. The objective is the
high-frequency gain log10 |khf| (the zpk gain). IPOPT solves from several
starts (heuristic and seeded random), in parallel with joblib.

Takes: Problem, Bounds, ControllerStructure.  Returns: candidate controllers.

References
----------
Chait, Y., Chen, Q., Hollot, C. V. (1999). Automatic loop-shaping of QFT
controllers via linear programming. J. Dyn. Sys. Meas. Control 121(3).
Horowitz, I. (1993). Quantitative Feedback Design Theory (QFT).
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, field, replace
from functools import cached_property

import numpy as np

from ..lti.nyquist import NyquistPlant
from ..lti.tf import ZPK
from ..model.problem import ROOT_DECADES, ControllerStructure
from ..qft.bounds import Bounds

__all__ = [
    "LoopShapeOptions",
    "Parametrization",
    "Candidate",
    "BoundField",
    "bound_fields",
    "shape_loop",
    "Polished",
    "polish_on_samples",
    "parameters_of",
]

_LN10 = math.log(10.0)
_FIELD_PENALTY = 20.0  # objective units (log10 khf) per dB of bound violation
_CLIFF_NODES = 2        # phase nodes each side taken at a contour cliff (see bound_fields)


@dataclass(frozen=True)
class LoopShapeOptions:
    """Settings of the loop-shaping NLP.

    margin_db : clearance of the nominal loop from the forbidden set at each
        design frequency [dB].
    n_starts : starts per controller sign (one heuristic, the rest random).
    root_decades : roots range over [ω_min, ω_max] of the design frequencies
        widened by this many decades on each side.
    zeta : bounds on the damping of complex pairs.
    max_iter : IPOPT iterations per start.
    first_iter : IPOPT iterations per start in a first pass; only when no start
        is feasible after it do the unfinished starts go on, up to ``max_iter``
        in all (starts that have not converged by then rarely become the best,
        and most of the stage's time went into them: over the corpus and the
        shipped examples every feasible solution of round 0 took at most 306
        iterations, and no start continued past the first pass became feasible;
        400 was tried and lost toolbox_ex5_acc 19 dB: its starts all reach
        −73.64 dB, the one that ran 700 iterations ends a little lower, and the
        polish from the others' point stops at −54.33 dB; 350 was tried again
        with the polish going on from its iteration limit and the low-frequency
        failures bounded at once: the corpus kept its khf with seed 0, but
        toolbox_ex5_acc with seed 1 ended at −63.62 dB instead of −73.63 dB).
        Within the first pass a start still 40 dB above a controller known to meet
        the bounds after 300 iterations is given up (``shape_loop``'s
        ``reference_log10``, _HOPELESS_AFTER): it goes on with the unfinished
        ones when no start is feasible.
    n_jobs : joblib workers; starts are split into one chunk per worker.
    stability_shift : closed-loop poles must lie left of −shift·ω_min (Routh on
        the shifted polynomial).
    hops : basin-hopping rounds after the starts (split over the workers).
    hop_patience : 0, or the search goes on past ``hops`` rounds until this many
        solved hops in a row (hops whose root set has a stabilizing gain, each an
        NLP solve) have found no lower basin, up to _HOP_CAP × ``hops`` rounds in
        all. Where the hops are the search (no screened basin) a fixed count
        decides by itself which basin is reached: on toolbox example 10 the basin
        16 rounds reach from the hand design's depends on the seed and on the last
        bits of the start (within 0.5 dB of the best for 11 of 18 seed and rounding
        variants, 17 of 18 with a patience of 16; ``python
        benchmarks/bench_hops.py --perturb 3``). Counted in solves, never in time.
    hop_swap : slot swaps, for structures with real and complex roots of one kind
        (zeros or poles). The parametrization gives each root a slot, and two
        basins that hold much the same roots in other slots lie far apart in x,
        beyond the hop's random step (example 10's 10.22 dB basin has a real zero
        at the box top and a zero pair at 63 rad/s; its −13.30 dB one, the pair's
        ωn at the top and real zeros at 4.7 and 23 rad/s). With ``hop_swap`` > 0
        every new incumbent's swaps (a real root's log-magnitude exchanged with a
        complex pair's log ωn) are hop starts first, each once, the newest
        incumbent's before those left of earlier ones; then each random hop swaps
        with this probability, and moves a third as far (example 10: 18 of 18
        variants within 0.5 dB with the patience, and 6 of 6 seeds without the
        hand design instead of 3, ``bench_hops.py --perturb 3``, ``--no-hand``).
    """

    margin_db: float = 0.05
    n_starts: int = 8
    seed: int = 0
    root_decades: float = ROOT_DECADES
    zeta: tuple[float, float] = (0.1, 1.5)
    max_iter: int = 1500
    first_iter: int = 700
    n_jobs: int = 1
    stability_shift: float = 0.01
    hops: int = 16
    hop_patience: int = 0
    hop_swap: float = 0.0


@dataclass(frozen=True)
class Candidate:
    """One NLP solution."""

    zpk: ZPK
    x: np.ndarray
    sign: int
    log10_khf: float
    status: str
    min_margin_db: float
    nominal_stable: bool
    iterations: int
    seconds: float
    start: int

    @property
    def feasible(self) -> bool:
        return self.nominal_stable and self.min_margin_db >= -1e-3


# ---------------------------------------------------------------------------
# parametrization
# ---------------------------------------------------------------------------

@dataclass(frozen=True)
class Parametrization:
    """x = [log10 k, log10 a_zeros…, log10 b_poles…, (log10 ωn, ζ) zero pairs…,
    (log10 ωn, ζ) pole pairs…]; G = sign·k·Π(s+a)·Π(s²+2ζωn s+ωn²) /
    (s^i·Π(s+b)·Π(…))."""

    structure: ControllerStructure
    sign: int

    @property
    def n(self) -> int:
        s = self.structure
        return 1 + s.real_zeros + s.real_poles + 2 * s.complex_zeros + 2 * s.complex_poles

    def slices(self) -> dict[str, slice]:
        s = self.structure
        i = 1
        out = {}
        for name, count, width in (("rz", s.real_zeros, 1), ("rp", s.real_poles, 1),
                                   ("cz", s.complex_zeros, 2), ("cp", s.complex_poles, 2)):
            out[name] = slice(i, i + count * width)
            i += count * width
        return out

    def to_zpk(self, x: np.ndarray) -> ZPK:
        x = np.asarray(x, dtype=float)
        sl = self.slices()
        zeros = list(-10.0 ** x[sl["rz"]])
        poles = [0.0] * self.structure.integrators + list(-10.0 ** x[sl["rp"]])
        for name, target in (("cz", zeros), ("cp", poles)):
            v = x[sl[name]].reshape(-1, 2)
            for lw, zeta in v:
                wn = 10.0 ** lw
                re = -zeta * wn
                im = wn * math.sqrt(max(0.0, 1.0 - zeta * zeta))
                if zeta >= 1.0:
                    # overdamped: two real roots with the same ωn² product
                    r = wn * math.sqrt(zeta * zeta - 1.0)
                    target += [re + r, re - r]
                else:
                    target += [complex(re, im), complex(re, -im)]
        return ZPK(self.sign * 10.0 ** x[0], np.array(zeros, complex), np.array(poles, complex))

    @staticmethod
    def vector_of(structure: ControllerStructure, zpk: ZPK) -> tuple[int, np.ndarray] | None:
        """(sign, x) of a controller with exactly this structure's roots (integrators
        at 0, the other roots in the open left half plane, as many real and complex
        ones of each kind), else None."""
        z, p = np.asarray(zpk.zeros, complex), np.asarray(zpk.poles, complex)
        at_zero = np.abs(p) <= 1e-12
        if np.any(np.abs(z) <= 1e-12) or int(at_zero.sum()) != structure.integrators:
            return None
        p = p[~at_zero]
        parts = []
        for roots, n_real, n_pairs in ((z, structure.real_zeros, structure.complex_zeros),
                                       (p, structure.real_poles, structure.complex_poles)):
            if np.any(roots.real >= 0.0):
                return None
            real = np.abs(roots.imag) <= 1e-9 * np.abs(roots)
            upper = roots[~real & (roots.imag > 0)]
            if int(real.sum()) != n_real or upper.size != n_pairs or \
                    int((~real).sum()) != 2 * n_pairs:
                return None
            wn = np.abs(upper)
            parts.append((np.sort(np.log10(-roots[real].real)),
                          np.column_stack([np.log10(wn), -upper.real / wn]).ravel()))
        x = np.concatenate([[math.log10(abs(zpk.gain))], parts[0][0], parts[1][0],
                            parts[0][1], parts[1][1]])
        return (1 if zpk.gain > 0 else -1), x

    def bounds(self, w_lo: float, w_hi: float, zeta: tuple[float, float]
               ) -> tuple[np.ndarray, np.ndarray]:
        lo = np.full(self.n, math.log10(w_lo))
        hi = np.full(self.n, math.log10(w_hi))
        lo[0], hi[0] = -12.0, 20.0
        sl = self.slices()
        for name in ("cz", "cp"):
            idx = np.arange(sl[name].start, sl[name].stop)
            zi = idx[1::2]
            lo[zi], hi[zi] = zeta
        return lo, hi

    def loop_sx(self, x, omega: np.ndarray, p0_db: np.ndarray, p0_deg: np.ndarray,
                sign=None):
        """casadi SX: (mag_db, phase_deg) of L0 at each ω (lists of expressions).

        ``sign`` may be symbolic (±1); default the parametrization's own. The
        expressions of one frequency are built once, with ω, the plant's response
        and the sign symbolic, and evaluated at every ω by casadi (``map``): built
        term by term in Python, toolbox-1's 120 frequencies took 0.26 s, most of a
        polish round's setup.
        """
        import casadi as ca

        n_w = len(omega)
        if n_w == 0:
            return [], []
        one = self._frequency_function()
        sign = self.sign if sign is None else sign
        mags, phases = one.map(n_w)(x, ca.DM(np.asarray(omega, float)).T,
                                    ca.DM(np.asarray(p0_db, float)).T,
                                    ca.DM(np.asarray(p0_deg, float)).T, sign)
        return ca.vertsplit(mags.T), ca.vertsplit(phases.T)

    def _frequency_function(self):
        """casadi Function (x, ω, |P| dB, ∠P deg, sign) → (|L0| dB, ∠L0 deg) at one
        frequency, the same operations in the same order for every ω."""
        import casadi as ca

        sl = self.slices()
        s = self.structure
        x = ca.SX.sym("x", self.n)
        w, pdb, pdeg, sign = (ca.SX.sym(nm) for nm in ("w", "pdb", "pdeg", "sign"))
        mag = pdb + 20.0 * x[0] - 20.0 * s.integrators * ca.log10(w)
        ph = pdeg - 90.0 * s.integrators + 90.0 * (1.0 - sign)
        for sign_r, name in ((1.0, "rz"), (-1.0, "rp")):
            for i in range(sl[name].start, sl[name].stop):
                a = ca.exp(_LN10 * x[i])
                mag += sign_r * 10.0 * ca.log10(w * w + a * a)
                ph += sign_r * ca.atan2(w, a) * 180.0 / math.pi
        for sign_r, name in ((1.0, "cz"), (-1.0, "cp")):
            for i in range(sl[name].start, sl[name].stop, 2):
                wn = ca.exp(_LN10 * x[i])
                zeta = x[i + 1]
                re = wn * wn - w * w
                im = 2.0 * zeta * wn * w
                mag += sign_r * 10.0 * ca.log10(re * re + im * im)
                ph += sign_r * ca.atan2(im, re) * 180.0 / math.pi
        return ca.Function("loop_at", [x, w, pdb, pdeg, sign], [mag, ph])

    def controller_polys_sx(self, x, sign=None):
        """casadi SX coefficient lists (descending) of G's numerator and denominator
        (denominator without the integrators)."""
        import casadi as ca

        sl = self.slices()
        sign = self.sign if sign is None else sign
        num = [sign * ca.exp(_LN10 * x[0])]
        den = [ca.SX(1.0)]
        for name, target in (("rz", "num"), ("rp", "den")):
            for i in range(sl[name].start, sl[name].stop):
                a = ca.exp(_LN10 * x[i])
                if target == "num":
                    num = _polymul_sx(num, [1.0, a])
                else:
                    den = _polymul_sx(den, [1.0, a])
        for name, target in (("cz", "num"), ("cp", "den")):
            for i in range(sl[name].start, sl[name].stop, 2):
                wn = ca.exp(_LN10 * x[i])
                quad = [1.0, 2.0 * x[i + 1] * wn, wn * wn]
                if target == "num":
                    num = _polymul_sx(num, quad)
                else:
                    den = _polymul_sx(den, quad)
        return num, den


def _polymul_sx(a: list, b: list) -> list:
    out = [0.0] * (len(a) + len(b) - 1)
    for i, ai in enumerate(a):
        for j, bj in enumerate(b):
            out[i + j] = out[i + j] + ai * bj
    return out


def _shift(coeffs: list, sigma: float) -> list:
    """Coefficients of q(s) = p(s − σ): q Hurwitz ⇔ every root of p has Re < −σ."""
    if sigma == 0.0:
        return coeffs
    n = len(coeffs) - 1
    out = [0.0] * (n + 1)
    for i, c in enumerate(coeffs):
        m = n - i  # c·(s − σ)^m
        for k in range(m + 1):
            out[n - k] = out[n - k] + c * math.comb(m, k) * (-sigma) ** (m - k)
    return out


def _routh_first_column(coeffs: list) -> list:
    """Routh array first column (entries after the first) of a polynomial given
    by symbolic coefficients (descending). Stable iff all are > 0 (with c0 > 0)."""
    n = len(coeffs) - 1
    if n <= 0:
        return []
    row0 = list(coeffs[0::2])
    row1 = list(coeffs[1::2])
    width = len(row0)
    row1 += [0.0] * (width - len(row1))
    out = [row1[0]]
    prev, cur = row0, row1
    for _ in range(n - 1):
        if isinstance(cur[0], int | float) and cur[0] == 0:
            # a numeric zero pivot: the polynomial is not Hurwitz (a Hurwitz
            # polynomial's first column is > 0 throughout); the rest says so
            # instead of dividing by zero
            return out + [-1.0] * (n - len(out))
        nxt = []
        for j in range(width - 1):
            nxt.append((cur[0] * prev[j + 1] - prev[0] * cur[j + 1]) / cur[0])
        nxt.append(0.0)
        out.append(nxt[0])
        prev, cur = cur, nxt
    return out


# ---------------------------------------------------------------------------
# the bound field
# ---------------------------------------------------------------------------

@dataclass(frozen=True)
class BoundField:
    """Signed magnitude distance to the forbidden set at one frequency, on a grid.

    values[i, j] at phase_deg[i], mag_db[j]: positive = allowed by that many dB
    (capped), negative = forbidden. ``up``/``down`` say per phase whether the
    region above / below the grid is allowed (+1) or forbidden (−1).
    """

    omega: float
    phase_deg: np.ndarray
    mag_db: np.ndarray
    values: np.ndarray
    up: np.ndarray
    down: np.ndarray

    @cached_property
    def _bilinear(self):
        from scipy.interpolate import RegularGridInterpolator

        return RegularGridInterpolator((self.phase_deg, self.mag_db), self.values)

    def evaluate(self, phase_deg: np.ndarray, mag_db: np.ndarray) -> np.ndarray:
        """numpy evaluation (bilinear) of the same field, for start selection."""
        ph = np.mod(np.asarray(phase_deg, float), 360.0) - 360.0
        m = np.asarray(mag_db, float)
        mc = np.clip(m, self.mag_db[0], self.mag_db[-1])
        base = self._bilinear(np.stack([ph, mc], axis=-1))
        up = np.interp(ph, self.phase_deg, self.up)
        down = np.interp(ph, self.phase_deg, self.down)
        return base + up * np.maximum(m - self.mag_db[-1], 0) + \
            down * np.maximum(self.mag_db[0] - m, 0)


def bound_fields(bounds: Bounds, *, phase_step_deg: float = 2.0, mag_step_db: float = 0.5,
                 dilation_deg: float = 3.0, cap_db: float = 40.0) -> list[BoundField]:
    """One :class:`BoundField` per bound frequency.

    The distance at a phase node is the minimum over the bound's phase nodes
    within ±``dilation_deg`` (never fewer than one node each side: conservative
    between nodes), and over a wider window at contour cliffs.
    """
    out = []
    n_phase = bounds.phase_deg.size
    node_step = 360.0 / n_phase
    half = max(1, int(round(dilation_deg / node_step)))
    grid_phase = np.linspace(-360.0, 0.0, int(round(360.0 / phase_step_deg)) + 1)
    for j, w in enumerate(bounds.omega):
        table = bounds.forbidden[j]  # (n_phase, k, 2)
        finite = table[np.isfinite(table)]
        if finite.size:
            lo = math.floor(float(finite.min()) - 30.0)
            hi = math.ceil(float(finite.max()) + 30.0)
        else:
            lo, hi = -60.0, 60.0
        mags = np.arange(lo, hi + mag_step_db / 2, mag_step_db)
        # vertical signed distance at every bound node
        lo_e = table[..., 0]
        hi_e = table[..., 1]
        with np.errstate(invalid="ignore"):
            d = np.maximum(lo_e[:, None, :] - mags[None, :, None],
                           mags[None, :, None] - hi_e[:, None, :])
        d = np.where(np.isnan(d), np.inf, d).min(axis=-1)  # (n_phase, n_mag)
        d = np.clip(d, -cap_db, cap_db)
        # conservative in phase: worst over the neighbourhood; where the field
        # jumps (the near-vertical side of a closed stability contour) over a
        # wider one, because the smoothing spline would otherwise round the
        # cliff into the forbidden side
        near = np.stack([np.roll(d, s, axis=0) for s in range(-half, half + 1)])
        wide = np.stack([np.roll(d, s, axis=0) for s in range(-_CLIFF_NODES * half,
                                                              _CLIFF_NODES * half + 1)])
        cliff = (wide.max(axis=0) - wide.min(axis=0)) > 6.0
        d = np.where(cliff, wide.min(axis=0), near.min(axis=0))
        # resample to the coarser phase grid (worst over each cell)
        node_phase = bounds.phase_deg
        idx = np.round((np.mod(grid_phase, 360.0) - 360.0 - node_phase[0]) / node_step
                       ).astype(int) % n_phase
        vals = d[idx]
        top = np.where(np.isnan(hi_e), -np.inf, hi_e).max(axis=1) == np.inf
        bottom = np.where(np.isnan(lo_e), np.inf, lo_e).min(axis=1) == -np.inf
        up = np.where(top[idx], -1.0, 1.0)
        down = np.where(bottom[idx], -1.0, 1.0)
        out.append(BoundField(float(w), grid_phase, mags, vals, up, down))
    return out


# ---------------------------------------------------------------------------
# solving
# ---------------------------------------------------------------------------

@dataclass
class _NLPData:
    """Plain data (picklable) from which a worker builds the NLP.

    ``param.sign`` is ignored: the sign is an NLP parameter set per start.
    """

    param: Parametrization
    omega: np.ndarray
    p0_db: np.ndarray
    p0_deg: np.ndarray
    fields: list[BoundField]
    stability_polys: list[tuple[np.ndarray, np.ndarray, int]]
    lbx: np.ndarray
    ubx: np.ndarray
    margin_db: float
    max_iter: int
    scale_hint: list[float] = field(default_factory=list)
    stability_shift: float = 0.0
    # log10 khf of a controller known to meet the bounds (the global stage's best
    # seed in a fresh round; a batch's feasible starts add their own as they end):
    # a start still far above it late is given up
    reference_log10: float | None = None
    give_up: bool = True  # False: no start is given up (the unfinished ones' second pass)


def _periodic_bspline(fld: BoundField) -> tuple[list[list[float]], np.ndarray]:
    """Knots and control points of a cubic B-spline quasi-interpolant of a field
    (control points = grid values).

    No linear solve: it reproduces the field exactly where it is linear in
    magnitude (next to every bound edge) and rounds its kinks; periodic in
    phase by wrapping three nodes at each end. The control points are column-
    major (phase fastest), as ``casadi.bspline`` takes them.
    """
    ph = fld.phase_deg
    h1 = ph[1] - ph[0]
    core = fld.values[:-1]  # drop the duplicated 0° node
    wrap = 3
    vals = np.concatenate([core[-wrap:], core, core[:wrap + 1]], axis=0)
    g1 = ph[0] + h1 * np.arange(-wrap, core.shape[0] + wrap + 1)
    g2 = fld.mag_db
    h2 = g2[1] - g2[0]
    k1 = np.concatenate([[g1[0] - 2 * h1, g1[0] - h1], g1, [g1[-1] + h1, g1[-1] + 2 * h1]])
    k2 = np.concatenate([[g2[0] - 2 * h2, g2[0] - h2], g2, [g2[-1] + h2, g2[-1] + 2 * h2]])
    return [k1.tolist(), k2.tolist()], vals.ravel(order="F")


def _routh_sx(param: Parametrization, xs, sign, stability_polys: list, shift: float,
              scale_hint: list[float]) -> list:
    """Routh first-column entries (all must be > 0) of each plant's closed-loop
    characteristic polynomial, frequency-shifted by ``shift`` and scaled by the
    plant's ``scale_hint`` (geometric mean root magnitude at the start)."""
    routh = []
    gnum, gden = param.controller_polys_sx(xs, sign=sign)
    n_int = param.structure.integrators
    for k, entry in enumerate(stability_polys):
        if isinstance(entry, NyquistPlant):  # measured: no polynomial, checked afterwards
            continue
        pn, pd, cancel = entry
        # char = pd·s^n_int·gden + pn·gnum, with s^cancel divided out
        den_l = _polymul_sx([float(c) for c in pd], gden + [0.0] * n_int)
        num_l = _polymul_sx([float(c) for c in pn], gnum)
        width = max(len(den_l), len(num_l))
        den_l = [0.0] * (width - len(den_l)) + den_l
        num_l = [0.0] * (width - len(num_l)) + num_l
        char = [a + b for a, b in zip(den_l, num_l, strict=True)]
        if cancel:
            char = char[:-cancel]
        while len(char) > 1 and isinstance(char[0], float) and char[0] == 0.0:
            char = char[1:]
        char = _shift(char, shift)
        ws = scale_hint[k] if k < len(scale_hint) else 1.0
        scaled = [c / ws ** i for i, c in enumerate(char)]
        lead = scaled[0]
        scaled = [c / lead for c in scaled]
        routh += _routh_first_column(scaled)
    return routh


# MUMPS (IPOPT's linear solver) settings for the polish. IPOPT's default workspace
# of 10x MUMPS's own estimate (1000 %) is allocated at every factorization (MUMPS
# enlarges a short one itself): python benchmarks/bench_polish.py, toolbox_1,
# 16,787 points, 4.76 s -> 2.03 s. Ordering: AMD (0). QAMD (6) was chosen when G's
# parameters were dense columns across every row; with G's response lifted to
# per-frequency variables a row touches a few columns, and AMD solves the same
# programs to the same optima faster (python benchmarks/bench_polish.py
# --synthesis --orderings 0 6 --example toolbox_2: 6.5 against 8.1 s;
# docs/synthesis.md, Speed).
_MUMPS = {"ipopt.mumps_pivot_order": 0, "ipopt.mumps_mem_percent": 50}


# A start whose objective (log10 khf plus the slacks' penalty) is still more than
# _HOPELESS_LOG10 (40 dB) above the best known controller after _HOPELESS_AFTER
# iterations is given up ("User_Requested_Stop"; it goes on with the unfinished
# starts when no start is feasible). On toolbox_2, 4 of its 8 starts ran their 700
# iterations 40-60 dB above the best seed and ended infeasible: 85 % of the stage's
# CPU time; its two starts that reach the optimum were 12 dB above the seed at
# iteration 200 (one had been far above it at 150). Over the corpus no khf changed.
_HOPELESS_AFTER = 300
_HOPELESS_LOG10 = 2.0


def _hopeless_callback(n_x: int, n_g: int, state: dict):
    """A casadi iteration callback that stops IPOPT when the iterate is hopeless:
    ``state["on"]``, ``state["reference"]`` (log10 khf) set, at least
    _HOPELESS_AFTER iterations (``state["iter"]``, reset by the caller per solve),
    and the objective above the reference by more than _HOPELESS_LOG10."""
    import casadi as ca

    class Hopeless(ca.Callback):
        def __init__(self):
            ca.Callback.__init__(self)
            self.construct("hopeless", {})

        def get_n_in(self):
            return ca.nlpsol_n_out()

        def get_n_out(self):
            return 1

        def get_name_in(self, i):
            return ca.nlpsol_out(i)

        def get_name_out(self, i):
            return "ret"

        def get_sparsity_in(self, i):
            name = ca.nlpsol_out(i)
            if name == "f":
                return ca.Sparsity.scalar()
            if name in ("x", "lam_x"):
                return ca.Sparsity.dense(n_x)
            if name in ("g", "lam_g"):
                return ca.Sparsity.dense(n_g)
            return ca.Sparsity(0, 0)

        def eval(self, arg):
            state["iter"] += 1
            ref = state.get("reference")
            stop = state["on"] and ref is not None and state["iter"] >= _HOPELESS_AFTER and \
                float(arg[1]) > ref + _HOPELESS_LOG10
            return [1 if stop else 0]

    return Hopeless()


def _build_solver(data: _NLPData):
    import casadi as ca

    n = data.param.n
    xs = ca.SX.sym("x", n)
    sg = ca.SX.sym("sign")
    mags, phases = data.param.loop_sx(xs, data.omega, data.p0_db, data.p0_deg, sign=sg)
    routh = _routh_sx(data.param, xs, sg, data.stability_polys, data.stability_shift,
                      data.scale_hint)
    loop_f = ca.Function("loop", [xs, sg], [ca.vertcat(*mags), ca.vertcat(*phases),
                                            ca.vertcat(*routh) if routh else ca.SX(0, 1)])
    x = ca.MX.sym("x", n)
    sign = ca.MX.sym("sign")
    m_mx, p_mx, r_mx = loop_f(x, sign)
    g = []
    for k, fld in enumerate(data.fields):
        knots, coeffs = _periodic_bspline(fld)
        lut = ca.Function.bspline(f"field{k}", knots, coeffs.tolist(), [3, 3], 1, {})
        up = ca.interpolant(f"up{k}", "linear", [fld.phase_deg], fld.up)
        down = ca.interpolant(f"down{k}", "linear", [fld.phase_deg], fld.down)
        ph = p_mx[k] - 360.0 * ca.floor(p_mx[k] / 360.0) - 360.0
        m = m_mx[k]
        mc = ca.fmin(ca.fmax(m, fld.mag_db[1]), fld.mag_db[-2])
        val = lut(ca.vertcat(ph, mc)) + up(ph) * ca.fmax(m - fld.mag_db[-2], 0.0) + \
            down(ph) * ca.fmax(fld.mag_db[1] - m, 0.0)
        g.append(val)
    n_field = len(g)
    n_routh = r_mx.shape[0]
    # Elastic (exact-penalty) form: every constraint gets a slack that costs
    # ρ per unit in the objective, so every start converges somewhere and a
    # start that can be made feasible ends with zero slacks at the constrained
    # optimum (ρ above the multipliers: ~0.1 log10-gain per dB here).
    # Routh conditions stay hard: starts are nominally stable (see _best_gain) and
    # the interior-point iterates keep them so.
    slack = ca.MX.sym("slack", n_field)
    g_all = ca.vertcat(ca.vertcat(*g) + slack, r_mx)
    lbg = np.concatenate([np.full(n_field, data.margin_db), np.zeros(n_routh)])
    nlp = {"x": ca.vertcat(x, slack), "p": sign,
           "f": x[0] + _FIELD_PENALTY * ca.sum1(slack), "g": g_all}
    opts = {"ipopt.print_level": 0, "print_time": 0, "ipopt.sb": "yes",
            "ipopt.max_iter": data.max_iter, "ipopt.tol": 1e-7,
            "ipopt.acceptable_tol": 1e-5,
            "ipopt.mu_strategy": "adaptive", "ipopt.mu_max": 1e-2,
            # quasi-Newton: building casadi's exact Hessian of the B-spline fields
            # was most of the solver's build (the solve itself is fast); the
            # examples reached the same optima (one-off runs, docs/synthesis.md)
            "ipopt.hessian_approximation": "limited-memory"}
    state = {"iter": 0, "reference": data.reference_log10, "on": data.give_up}
    callback = _hopeless_callback(n + n_field, n_field + n_routh, state)
    opts["iteration_callback"] = callback
    solver = ca.nlpsol("loopshape", "ipopt", nlp, opts)
    margins = ca.Function("margins", [x, sign], [ca.vertcat(*g, r_mx)])
    # (the callback object must outlive the solver: it is returned with it)
    return solver, lbg, margins, n_field, (callback, state)


def _solve_batch(data: _NLPData, starts: list[tuple[int, int, np.ndarray]], hops: int = 0,
                 seed: int = 0, patience: int = 0, swap: float = 0.0) -> list[Candidate]:
    """Solve from each start, then ``hops`` rounds of monotonic basin hopping: perturb
    the incumbent's roots (±0.3 decade, ζ ±0.2), re-pick a stabilizing gain, re-solve,
    keep it if it is feasible and lower. With ``patience`` the hops go on until that
    many solved hops in a row found nothing lower (at most _HOP_CAP × ``hops`` rounds);
    with ``swap`` > 0 each incumbent's slot swaps come first, then random hops swap
    with that probability (``LoopShapeOptions.hop_swap``)."""
    solver, lbg, margins, n_field, (_callback, hopeless) = _build_solver(data)
    n = data.param.n
    lbx = np.concatenate([data.lbx, np.zeros(n_field)])
    ubx = np.concatenate([data.ubx, np.full(n_field, np.inf)])

    def solve(k: int, sign: int, x0: np.ndarray) -> Candidate:
        t0 = time.perf_counter()
        x0 = np.clip(x0, data.lbx, data.ubx)
        g0 = np.asarray(margins(x0, float(sign))).reshape(-1)[:n_field]
        s0 = np.maximum(0.0, lbg[:n_field] - g0) + 1e-3
        s0 = np.where(np.isfinite(s0), s0, 1e3)
        hopeless["iter"] = 0
        try:
            res = solver(x0=np.concatenate([x0, s0]), p=float(sign), lbx=lbx, ubx=ubx,
                         lbg=lbg, ubg=np.inf)
            stats = solver.stats()
            x = np.asarray(res["x"]).reshape(-1)[:n]
            status = str(stats.get("return_status", "unknown"))
            iters = int(stats.get("iter_count", 0))
        except RuntimeError as exc:  # evaluation failure inside IPOPT
            x, status, iters = x0, f"error: {exc}", 0
        x = np.clip(x, data.lbx, data.ubx)
        mar = np.asarray(margins(x, float(sign))).reshape(-1)[:n_field] - data.margin_db
        param = Parametrization(data.param.structure, int(sign))
        zpk = param.to_zpk(x)
        stable = all(_entry_stable(zpk, e) for e in data.stability_polys)
        return Candidate(zpk=zpk, x=x, sign=int(sign), log10_khf=float(x[0]), status=status,
                         min_margin_db=float(mar.min()) if mar.size else 0.0,
                         nominal_stable=stable, iterations=iters,
                         seconds=time.perf_counter() - t0, start=k)

    out = []
    for k, sign, x0 in starts:
        out.append(solve(k, sign, x0))
        if out[-1].feasible:
            # a feasible start of this batch is a reference too
            ref = hopeless.get("reference")
            hopeless["reference"] = out[-1].log10_khf if ref is None else \
                min(ref, out[-1].log10_khf)
    if not (hops and out):
        return out
    rng = np.random.default_rng(seed)
    # (the swaps draw from a stream of their own: without them the hops draw what
    # they always drew)
    swap_rng = np.random.default_rng([seed, 1])
    slots = _swap_slots(data.param) if swap > 0 else []
    sl = data.param.slices()
    zeta_idx = np.concatenate([np.arange(sl[nm].start, sl[nm].stop)[1::2]
                               for nm in ("cz", "cp")]).astype(int)
    best = min((c.log10_khf for c in out if c.feasible), default=math.inf)
    cap = _HOP_CAP * hops if patience else hops
    h = since = 0  # hop rounds drawn; solved hops since the last lower basin
    swapped: set[int] = set()  # the incumbents (by start number) whose swaps are queued
    queue: list[tuple[Candidate, int, int]] = []  # slot swaps not tried yet
    while h < cap and (h < hops or since < patience):
        feas = [c for c in out if c.feasible]
        inc = min(feas, key=lambda c: c.log10_khf) if feas else \
            min(out, key=lambda c: -c.min_margin_db)
        if slots and inc.start not in swapped:
            # a new incumbent: its every slot swap first, each once, before those
            # left of the incumbents before it
            swapped.add(inc.start)
            queue[:0] = [(inc, int(i), int(j)) for real, wn in slots for i in real
                         for j in wn]
        if queue:
            inc, i, j = queue.pop(0)
            x = inc.x.copy()
            x[i], x[j] = inc.x[j], inc.x[i]
        else:
            x = inc.x.copy()
            step = 1.0
            if slots and swap_rng.random() < swap:
                real, wn = slots[swap_rng.integers(len(slots))]
                i, j = real[swap_rng.integers(real.size)], wn[swap_rng.integers(wn.size)]
                x[i], x[j] = inc.x[j], inc.x[i]
                step = _SWAP_STEP
            x[1:] += step * rng.normal(0.0, 0.3, size=n - 1)
            x[zeta_idx] = inc.x[zeta_idx] + step * rng.normal(0.0, 0.2, size=zeta_idx.size)
        x = np.clip(x, data.lbx, data.ubx)
        param = Parametrization(data.param.structure, inc.sign)
        lk = _best_gain(param, x, data.fields, data.p0_db, data.p0_deg, data.margin_db,
                        data.stability_polys[0] if data.stability_polys else None)
        h += 1
        if lk is None:
            continue  # (no NLP solve: a gain scan only)
        x[0] = lk
        out.append(solve(10_000 + h - 1, inc.sign, x))
        since += 1
        if out[-1].feasible and out[-1].log10_khf < best - _HOP_LOWER:
            best, since = out[-1].log10_khf, 0
    return out


# with a hop patience, at most this many times ``hops`` hop rounds are drawn
_HOP_CAP = 4
# a hop's solution counts as a lower basin when it is this much lower [log10] (0.01 dB)
_HOP_LOWER = 0.0005
# a random hop that swaps slots moves the swapped root set by this share of the usual
# step: the swap is the move, and a root set near the incumbent's roots keeps a
# stabilizing gain more often
_SWAP_STEP = 1.0 / 3.0


def _swap_slots(param: Parametrization) -> list[tuple[np.ndarray, np.ndarray]]:
    """(indices of the real roots' log-magnitudes, of the complex pairs' log ωn) in x,
    for zeros and for poles where the structure has both."""
    sl = param.slices()
    out = []
    for real, pair in (("rz", "cz"), ("rp", "cp")):
        r = np.arange(sl[real].start, sl[real].stop)
        w = np.arange(sl[pair].start, sl[pair].stop)[0::2]
        if r.size and w.size:
            out.append((r, w))
    return out


def _loop_polys(g: ZPK, pn: np.ndarray, pd: np.ndarray
                ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(numerator, denominator, characteristic polynomial) of L = P·G, equal lengths."""
    from ..lti.tf import polymul_rows

    gn, gd = g.num_den()
    nl = polymul_rows(pn[None, :], gn)[0]
    dl = polymul_rows(pd[None, :], gd)[0]
    width = max(nl.size, dl.size)
    nl = np.pad(nl, (width - nl.size, 0))
    dl = np.pad(dl, (width - dl.size, 0))
    return nl, dl, nl + dl


def _entry_stable(g: ZPK, entry) -> bool:
    """One stability plant's closed loop under G: roots of the characteristic
    polynomial for (num, den, cancel), the Nyquist verdict for a measured plant."""
    if isinstance(entry, NyquistPlant):
        return entry.stable(g)
    return _nominal_stable(g, entry[0], entry[1])


def _entry_hint(g: ZPK, entry) -> float:
    return 1.0 if isinstance(entry, NyquistPlant) else _scale_hint(g, entry[0], entry[1])


def _nominal_stable(g: ZPK, pn: np.ndarray, pd: np.ndarray) -> bool:
    from ..lti.poly import batched_roots

    nl, dl, char = _loop_polys(g, pn, pd)
    # cancel exact s factors common to the loop
    k = 0
    while k < char.size - 1 and nl[-1 - k] == 0.0 and dl[-1 - k] == 0.0:
        k += 1
    char = char[:char.size - k] if k else char
    roots = batched_roots(char[None, :])[0]
    return bool(roots.size == 0 or np.all(roots.real < -1e-9 * np.maximum(1.0, np.abs(roots))))


def shape_loop(structure: ControllerStructure, signs: list[int], fields: list[BoundField],
               p0: np.ndarray, stability_polys: list[tuple[np.ndarray, np.ndarray, int]],
               options: LoopShapeOptions, *, warm: list[tuple[int, np.ndarray]] = (),
               w_range: tuple[float, float] | None = None,
               root_range: tuple[float, float] | None = None,
               reference_log10: float | None = None,
               progress=None) -> list[Candidate]:
    """Solve the loop-shaping NLP from several starts.

    Parameters
    ----------
    structure : ControllerStructure
    signs : controller signs to try (±1).
    fields : one BoundField per design frequency (same order as ``p0``).
    p0 : ndarray of complex, shape (n_freq,)
        Nominal plant response at the field frequencies.
    stability_polys : (num, den, cancel) of plants whose closed loop must be
        stable (the nominal first); ``cancel`` is the count of s factors
        cancelled in L.
    warm : (sign, x) warm starts, tried first.
    w_range : (ω_lo, ω_hi) of the design frequencies: widened by
        ``options.root_decades`` for the roots (unless ``root_range`` is given).
    root_range : (ω_lo, ω_hi), the box of every root magnitude [rad/s].
    reference_log10 : log10 khf of a controller known to meet the bounds, optional:
        a start still far above it late in its first pass is given up
        (_HOPELESS_AFTER); a feasible start's result is a reference for the
        starts after it in its worker.
    progress : callable(str), optional

    Returns
    -------
    list of Candidate, every start's result.
    """
    omega = np.array([f.omega for f in fields])
    p0_db = 20 * np.log10(np.abs(p0))
    p0_deg = np.rad2deg(np.unwrap(np.angle(p0)))
    if root_range is not None:
        w_lo, w_hi = root_range
    else:
        w_lo = (w_range[0] if w_range else omega.min()) / 10 ** options.root_decades
        w_hi = (w_range[1] if w_range else omega.max()) * 10 ** options.root_decades
    rng = np.random.default_rng(options.seed)
    base = Parametrization(structure, 1)
    lbx, ubx = base.bounds(w_lo, w_hi, options.zeta)
    starts: list[tuple[int, int, np.ndarray]] = []
    for sign, x in warm:
        starts.append((len(starts), int(sign), np.asarray(x, float)))
    band = (math.log10(w_range[0]) if w_range else math.log10(omega.min()),
            math.log10(w_range[1]) if w_range else math.log10(omega.max()))
    for sign in (signs if options.n_starts > 0 else []):  # (0: the warm starts only)
        param = Parametrization(structure, sign)
        for x in _starts(param, fields, p0_db, p0_deg, lbx, ubx, options.n_starts, rng,
                         options.margin_db, band,
                         stability_polys[0] if stability_polys else None):
            starts.append((len(starts), sign, x))
    if not starts:
        if progress:
            progress("  no start stabilizes the nominal loop")
        return []
    hint = [_entry_hint(base.to_zpk(starts[0][2]), e) for e in stability_polys]
    first = min(options.first_iter, options.max_iter)
    data = _NLPData(base, omega, p0_db, p0_deg, fields, stability_polys, lbx, ubx,
                    options.margin_db, first, hint,
                    options.stability_shift * float(w_range[0] if w_range else omega.min()),
                    reference_log10)
    workers = options.n_jobs if options.n_jobs > 0 else 2
    # a worker builds its own solver and (the first time) starts a process: below
    # three starts a worker that costs more than its starts take
    workers = max(1, min(workers, (len(starts) + options.hops) // 3))
    out = _solve_parallel(data, starts, workers, options.hops, options.seed,
                          options.hop_patience, options.hop_swap)
    unfinished = [i for i, c in enumerate(out) if c.status in _UNFINISHED]
    if first < options.max_iter and unfinished and not any(c.feasible for c in out):
        if progress:
            progress(f"  no start feasible after {first} iterations: {len(unfinished)} "
                     f"unfinished ones go on (up to {options.max_iter} in all)")
        more = _solve_parallel(replace(data, max_iter=options.max_iter - first,
                                       reference_log10=None, give_up=False),
                               [(i, out[i].sign, out[i].x) for i in unfinished], workers, 0,
                               options.seed)
        for c in more:  # (each keeps its start's number and the iterations of both)
            out[c.start] = replace(c, start=out[c.start].start,
                                   iterations=c.iterations + out[c.start].iterations)
    if progress:
        best = _best([out])
        progress(f"  {len(out)} starts solved"
                 + (f", best khf {10 ** best.log10_khf:.6g}" if best else ", none feasible"))
    return out


# statuses of a start that stopped before converging (at its iteration limit, or
# given up as hopeless)
_UNFINISHED = ("Maximum_Iterations_Exceeded", "User_Requested_Stop")


def _solve_parallel(data: _NLPData, starts: list[tuple[int, int, np.ndarray]], workers: int,
                    hops: int, seed: int, patience: int = 0, swap: float = 0.0
                    ) -> list[Candidate]:
    """Every start solved, split into one chunk per worker (joblib), then ``hops``
    basin-hopping rounds in all (and the ``patience``), split over the chunks."""
    n_chunks = max(1, min(len(starts), workers))
    chunks = [starts[c::n_chunks] for c in range(n_chunks)]
    if n_chunks == 1:
        return _solve_batch(data, chunks[0], hops, seed, patience, swap)
    from joblib import Parallel, delayed

    per_chunk = max(0, hops // n_chunks) if hops else 0
    patience_chunk = max(1, patience // n_chunks) if patience else 0
    results = Parallel(n_jobs=n_chunks)(
        delayed(_solve_batch)(data, c, per_chunk, seed + 7919 * i, patience_chunk, swap)
        for i, c in enumerate(chunks))
    return [c for r in results for c in r]


def _best(results: list[list[Candidate]]) -> Candidate | None:
    feas = [c for r in results for c in r if c.feasible]
    return min(feas, key=lambda c: c.log10_khf) if feas else None


def _scale_hint(g: ZPK, pn: np.ndarray, pd: np.ndarray) -> float:
    """Geometric mean of the closed-loop root magnitudes at a start (for Routh scaling)."""
    char = _loop_polys(g, pn, pd)[2]
    nz = np.flatnonzero(char)
    if nz.size < 2:
        return 1.0
    first, last = nz[0], nz[-1]
    deg = last - first
    if deg <= 0:
        return 1.0
    return float(abs(char[last] / char[first]) ** (1.0 / deg))


def _starts(param: Parametrization, fields: list[BoundField], p0_db: np.ndarray,
            p0_deg: np.ndarray, lbx: np.ndarray, ubx: np.ndarray, n_starts: int,
            rng: np.random.Generator, margin_db: float = 0.05,
            band: tuple[float, float] | None = None,
            plant: tuple[np.ndarray, np.ndarray, int] | None = None,
            screen: int = 8) -> list[np.ndarray]:
    """A heuristic start (roots spread log-evenly across the design band) and the
    best random ones: ``screen``·n random root sets are drawn, each gets its lowest
    stabilizing gain that clears every bound (else its best one), and the sets with
    the best worst-case bound margin are kept. The screen is cheap (no NLP) and
    matters for open-loop unstable plants, where most random sets cannot be
    stabilized by any gain."""
    omega = np.array([f.omega for f in fields])
    sl = param.slices()
    w_min, w_max = band if band else (math.log10(omega.min()), math.log10(omega.max()))
    first = np.zeros(param.n)
    nz = sl["rz"].stop - sl["rz"].start
    npl = sl["rp"].stop - sl["rp"].start
    first[sl["rz"]] = np.linspace(w_min, (w_min + w_max) / 2, nz) if nz else []
    first[sl["rp"]] = np.linspace((w_min + w_max) / 2 + 0.5, w_max + 1.0, npl) if npl else []
    for name, base in (("cz", w_min + 0.3 * (w_max - w_min)), ("cp", w_max + 0.5)):
        idx = np.arange(sl[name].start, sl[name].stop)
        first[idx[0::2]] = base
        first[idx[1::2]] = 0.7
    pool: list[tuple[float, int, np.ndarray]] = []
    heuristic = None
    n_draw = max(1, n_starts) * max(1, screen)
    for k in range(n_draw + 1):
        if k == 0:
            x = first.copy()
        else:
            x = np.zeros(param.n)
            x[1:] = rng.uniform(w_min - 1.0, w_max + 1.0, size=param.n - 1)
            if k % 2 and nz + npl:
                # lead-type draw: the lower real roots become the zeros (phase lead
                # below crossover, as stabilizing an unstable or integrating plant needs)
                real = np.sort(rng.uniform(w_min - 2.0, w_max + 1.5, size=nz + npl))
                x[sl["rz"]] = real[:nz]
                x[sl["rp"]] = real[nz:]
            for name in ("cz", "cp"):
                idx = np.arange(sl[name].start, sl[name].stop)
                x[idx[1::2]] = rng.uniform(0.2, 1.0, size=idx[1::2].size)
        x = np.clip(x, lbx, ubx)
        found = _best_gain(param, x, fields, p0_db, p0_deg, margin_db, plant, with_score=True)
        if found is None:
            continue
        x[0], score = found
        x = np.clip(x, lbx, ubx)
        if k == 0:
            heuristic = x
        else:
            pool.append((score, k, x))
    pool.sort(key=lambda t: (-t[0], t[1]))
    starts = [heuristic] if heuristic is not None else []
    starts += [x for _, _, x in pool[: max(0, n_starts - len(starts))]]
    return starts


def _best_gain(param: Parametrization, x: np.ndarray, fields: list[BoundField],
               p0_db: np.ndarray, p0_deg: np.ndarray, margin_db: float = 0.05,
               plant: tuple[np.ndarray, np.ndarray, int] | None = None,
               with_score: bool = False):
    """log10 k for a start: among gains whose nominal closed loop is stable, the
    lowest that clears every bound, else the one with the best worst margin.
    None if no scanned gain stabilizes the nominal loop."""
    x = x.copy()
    x[0] = 0.0
    g = param.to_zpk(x)
    omega = np.array([f.omega for f in fields])
    gl = g.freqresp(omega)
    mag0 = p0_db + 20 * np.log10(np.abs(gl))
    ph = p0_deg + np.rad2deg(np.unwrap(np.angle(gl)))
    gains = np.arange(-10.0, 16.0, 0.05)
    worst = np.full(gains.size, np.inf)
    for i, f in enumerate(fields):
        worst = np.minimum(worst, f.evaluate(np.full(gains.size, ph[i]), mag0[i] + 20 * gains))
    if plant is not None:
        stable = _stable_gains(g, plant, gains)
        worst = np.where(stable, worst, -np.inf)
        if not stable.any():
            return None
    ok = np.flatnonzero(worst >= margin_db)
    i = int(ok[0]) if ok.size else int(np.argmax(worst))
    if with_score:
        return float(gains[i]), float(worst[i])
    return float(gains[i])


def _stable_gains(g: ZPK, plant: tuple[np.ndarray, np.ndarray, int], log_gains: np.ndarray
                  ) -> np.ndarray:
    """Nominal closed-loop stability of sign·10^lk·G/|gain| for each lk (batched roots;
    the Nyquist verdict for a measured plant)."""
    from ..lti.poly import batched_roots

    if isinstance(plant, NyquistPlant):
        return plant.stable_gains(g, log_gains)
    pn, pd, cancel = plant
    nl, dl, _ = _loop_polys(ZPK(np.sign(g.gain), g.zeros, g.poles), pn, pd)
    chars = dl[None, :] + (10.0 ** log_gains)[:, None] * nl[None, :]
    if cancel:
        chars = chars[:, :-cancel]
    out = np.zeros(log_gains.size, dtype=bool)
    for i, r in enumerate(batched_roots(chars)):
        out[i] = r.size == 0 or bool(np.all(r.real < -1e-9 * np.maximum(1.0, np.abs(r))))
    return out


# ---------------------------------------------------------------------------
# polishing on the sampled closed loops
# ---------------------------------------------------------------------------

@dataclass(frozen=True)
class Polished:
    """Result of :func:`polish_on_samples`.

    Attributes
    ----------
    zpk : ZPK
        Controller G.
    x : ndarray, shape (n,)
        Its parameter vector.
    log10_khf : float
    status : str
        IPOPT's return status.
    iterations : int
        IPOPT iterations.
    seconds : float
    max_violation_db : float
        Largest elastic slack at the solution [dB] (0: every sampled constraint
        met with its margin).
    n_points : int
        (frequency, plant) points sampled.
    nominal_stable : bool
        Exact check of every stability plant's closed loop.
    prefilter, x_prefilter : ZPK and its DCParametrization vector, when F was
        shaped together with G (else None).
    """

    zpk: ZPK
    x: np.ndarray
    log10_khf: float
    status: str
    iterations: int
    seconds: float
    max_violation_db: float
    n_points: int
    nominal_stable: bool
    prefilter: ZPK | None = None
    x_prefilter: np.ndarray | None = None
    n_working: int = 0  # the sampled points in the last program (constraint generation)
    # the largest excess in units of its row's scale (a tracking band narrower
    # than 1 dB: the band's width; else dB), less 1 % of the row's margin
    max_violation_scaled: float = 0.0

    @property
    def feasible(self) -> bool:
        return self.nominal_stable and self.max_violation_scaled <= 1e-6

    @property
    def converged(self) -> bool:
        """IPOPT ended at a (possibly acceptable) local solution, not stopped short
        (its iteration limit, a failed restoration, the time limit)."""
        return self.status in _SOLVED


_BOUNDARY_CACHE: dict[bytes, np.ndarray] = {}


def _general_db(ca, terms: tuple[np.ndarray, ...], rows: np.ndarray, cols: np.ndarray,
                g_db, g_rad):
    """20·log10 |(A + B·G)/(C + D·G)| at sampled points as a casadi expression: the
    terms (each (n_plants, n_freq) complex) at (rows, cols), G of magnitude ``g_db``
    [dB] and phase ``g_rad`` [rad] (casadi column vectors, one entry a point)."""
    g = 10.0 ** (g_db / 20.0)
    g_re, g_im = g * ca.cos(g_rad), g * ca.sin(g_rad)
    a_, b_, c_, d_ = (t[rows, cols] for t in terms)

    def abs2(x, y):
        re = ca.DM(x.real) + ca.DM(y.real) * g_re - ca.DM(y.imag) * g_im
        im = ca.DM(x.imag) + ca.DM(y.real) * g_im + ca.DM(y.imag) * g_re
        return re * re + im * im + 1e-300  # (a zero numerator: -3000 dB, not -inf)

    return 10.0 * ca.log10(abs2(a_, b_)) - 10.0 * ca.log10(abs2(c_, d_))


def _boundaries(columns: list[np.ndarray], n_jobs: int = 1) -> list[np.ndarray]:
    """:func:`bounds.template_boundary` of each frequency's responses, remembered by
    their digest: the polish's rounds sample the same frequencies again (6 ms each
    on toolbox-1's 1,000-plant templates, 110 frequencies in its first round). The
    ones not remembered are computed on ``n_jobs`` joblib workers when there are
    more than _PARALLEL_BOUNDARIES of them."""
    import hashlib

    from joblib import Parallel, delayed

    from ..qft.bounds import template_boundary

    keys = [hashlib.blake2b(np.ascontiguousarray(c).tobytes(), digest_size=16).digest()
            for c in columns]
    missing = [k for k, key in enumerate(keys) if key not in _BOUNDARY_CACHE]
    if len(_BOUNDARY_CACHE) + len(missing) > 20000:
        _BOUNDARY_CACHE.clear()
        missing = list(range(len(columns)))
    if n_jobs != 1 and len(missing) > _PARALLEL_BOUNDARIES:
        found = Parallel(n_jobs=n_jobs)(delayed(template_boundary)(columns[k])
                                        for k in missing)
    else:
        found = [template_boundary(columns[k]) for k in missing]
    for k, b in zip(missing, found, strict=True):
        _BOUNDARY_CACHE[keys[k]] = b
    return [_BOUNDARY_CACHE[key] for key in keys]


# more boundaries to compute than this go to the joblib workers
_PARALLEL_BOUNDARIES = 16


def _rank_in_group(values: np.ndarray, group: np.ndarray) -> np.ndarray:
    """Each entry's rank within its group, the largest value first (0)."""
    order = np.lexsort((-values, group))
    starts = np.r_[0, np.flatnonzero(np.diff(group[order])) + 1]
    rank = np.empty(order.size, int)
    rank[order] = np.arange(order.size) - np.repeat(starts, np.diff(np.r_[starts, order.size]))
    return rank


_POLISH_PENALTY = 1000.0  # log10 khf per dB of slack: far above every multiplier seen
# a sampled point joins the polish's working set within this of its limit [dB]
_WORKING_DB = 0.5
_WORKING_PER_GROUP = 24
_WORKING_SHARE = 0.4  # a working set above this share of the points: all of them
_GENERATIONS = 12  # then every point
_SOLVED = ("Solve_Succeeded", "Solved_To_Acceptable_Level")
_HELD_DB = 1e-7  # a solution's excess within IPOPT's constraint tolerance [dB]


def polish_on_samples(problem, structure: ControllerStructure, sign: int, x0: np.ndarray,
                      templates, stability_polys: list[tuple[np.ndarray, np.ndarray, int]],
                      lbx: np.ndarray, ubx: np.ndarray, *, margin_db: float = 0.01,
                      tracking_margin_db: float = 0.05, stability_shift: float = 0.0,
                      max_iter: int = 300, max_iter_total: int | None = None,
                      max_seconds: float = math.inf,
                      shape_prefilter: tuple | None = None,
                      always: np.ndarray | None = None, prune_db: float = 3.0,
                      prune_far_db: float = 6.0, boundary_rows: int | None = None,
                      n_jobs: int = 1) -> Polished:
    """Minimize khf with every spec imposed on the sampled closed loops themselves.

    The bounds are an image of the specs on the Nichols chart, discretized in
    phase and smoothed for the NLP, so the bound-constrained optimum sits
    inside the true feasible set. Here each spec is imposed directly at every
    (frequency, template-boundary plant) point: with L = P_i·G and u = 1/|L|,
    |T|² = 1/(1 + 2u cos∠L + u²), |S| = u|T|, |PS| = |P||S|, |GS| = |G||S|
    (in dB, smooth in G's log-scaled roots); by the maximum principle the
    extremes over a template lie on its boundary. Tracking is imposed as the
    spread condition with a free prefilter magnitude f_j per frequency:
    lower + μ ≤ f_j + |T_i| ≤ upper − μ [dB] for every plant, μ =
    ``tracking_margin_db`` but at most 20 % of the band's width (the room left
    to fit a prefilter of fixed structure afterwards). With ``shape_prefilter``
    the f_j are instead |F(jω_j)| of a prefilter whose parameters are variables
    too, so that tracking itself is imposed. Every constraint group (one spec at
    one frequency) has an elastic slack (exact penalty); the Routh conditions
    stay hard. A start that does not meet a margin keeps the margin it has, down to
    a fifth of it.

    Parameters
    ----------
    problem : Problem
    structure : ControllerStructure
    sign : int, ±1
    x0 : ndarray, shape (n,)
        Start (a :class:`Parametrization` vector, e.g. a bound-constrained solution).
    templates : Templates
        Plant responses at the frequencies to constrain.
    stability_polys : list of (num, den, cancel)
        Plants whose closed loop must be stable (Routh, hard).
    lbx, ubx : ndarray, shape (n,)
    margin_db : float
        Margin below every spec bound [dB].
    shape_prefilter : (DCParametrization, xf0, lbf, ubf), optional
        Shape F of this parametrization together with G, from ``xf0`` within
        [lbf, ubf] (the result's ``prefilter``).
    always : ndarray of int, optional
        Template rows sampled at every frequency, on the boundary or not (the
        plants a dense check found: the sampled boundary is a polygon through
        template points, and a worst plant just inside it would stay unsampled).
    prune_db, prune_far_db : float
        A sampled point is dropped when, at the start, it lies more than
        ``prune_db`` below its (spec, frequency) group's worst point or more than
        ``prune_far_db`` below its limit, in every group it belongs to (the
        nominal and ``always`` rows are kept). ``inf`` keeps every point.
    boundary_rows : int, optional
        The template's boundary is taken over its first ``boundary_rows`` rows (the
        grid), and every later row (plants a dense check added) is sampled at every
        frequency: the boundary of the grid is then the same from round to round,
        and remembered (a row added to the template changed every frequency's
        boundary, 15 ms each, a second of toolbox-1's polish rounds).
    n_jobs : int
        joblib workers for the template boundaries not computed before.
    max_iter, max_iter_total : int
        IPOPT iterations per solve, and over all the solves of the constraint
        generation (None: no total); the work budget, the same on any machine.
    max_seconds : float
        Wall-time cap [s] (the user's time limit only: a result that depends on
        it depends on the machine's load).

    Returns
    -------
    Polished
    """
    import casadi as ca

    t_start = time.perf_counter()
    param = Parametrization(structure, int(sign))
    n = param.n
    omega = templates.omega
    n_w = omega.size
    xs = ca.SX.sym("x", n)
    g_db, g_deg = param.loop_sx(xs, omega, np.zeros(n_w), np.zeros(n_w))
    g_fun = ca.Function("g", [xs], [ca.vertcat(*g_db), ca.vertcat(*g_deg)])
    # the sampled points: template-boundary plants (and the nominal) per frequency
    cols, p_db, p_rad, pinned, plant_rows = [], [], [], [], []
    # rows every program keeps, however far inside the bounds they start
    pinned_rows = np.append(np.zeros(0, int) if always is None else np.asarray(always, int),
                            templates.nominal_index)
    n_rows = templates.response.shape[0]
    later = np.zeros(0, int) if boundary_rows is None else \
        np.arange(min(boundary_rows, n_rows), n_rows)
    edge = _boundaries([templates.response[:, j] if boundary_rows is None
                        else templates.response[:boundary_rows, j] for j in range(n_w)], n_jobs)
    for j in range(n_w):
        resp = templates.response[:, j]
        idx = np.union1d(np.union1d(edge[j], later), [templates.nominal_index])
        if always is not None and len(always):
            idx = np.union1d(idx, np.asarray(always, int))
        cols.append(np.full(idx.size, j))
        plant_rows.append(idx)
        p_db.append(20.0 * np.log10(np.abs(resp[idx])))
        p_rad.append(np.angle(resp[idx]))
        pinned.append(np.isin(idx, pinned_rows))
    cols = np.concatenate(cols)
    plant_rows = np.concatenate(plant_rows)
    # general and margins specs: (A, B, C, D) of every template plant (the sampled
    # points are the boundary of the template in P: for terms that depend on the
    # parameters otherwise, a heuristic the dense check corrects)
    general_terms = {sp.name: sp.terms.at(problem.plant, templates.parameters, omega,
                                          templates.response)
                     for sp in problem.specs if sp.is_general}
    p_db = np.concatenate(p_db)
    p_rad = np.concatenate(p_rad)
    pinned = np.concatenate(pinned)
    tracking = problem.tracking_spec
    track_w = tracking.active(omega) if tracking is not None else np.zeros(n_w, bool)
    track_index = np.cumsum(track_w) - 1  # frequency → its free prefilter magnitude
    n_f = int(track_w.sum())

    x = ca.MX.sym("x", n)
    if shape_prefilter is not None and n_f:
        f_param, xf0, lbf, ubf = shape_prefilter
        xfs = ca.SX.sym("xf", f_param.n)
        f_fun = ca.Function("fdb", [xfs], [ca.vertcat(*f_param.mag_db_sx(xfs, omega[track_w]))])
        f = ca.MX.sym("xf", f_param.n)
        f_mag = f_fun(f)
    else:
        shape_prefilter = None
        f = ca.MX.sym("f", n_f)  # free prefilter magnitude per tracking frequency [dB]
        f_mag = f
    # G's magnitude and phase at each frequency are variables of their own, tied to
    # x by equality constraints (lifting): a point's rows then touch only its
    # frequency's two, and IPOPT's KKT system stays block-sparse (G's parameters
    # would otherwise be dense columns across every row)
    gdb_w, gdeg_w = ca.MX.sym("gdb", n_w), ca.MX.sym("gdeg", n_w)

    def build(cols, p_db, p_rad, prow):
        """Every spec's excess expression at the points (cols: frequency index,
        p_db/p_rad: the plant's response, prow: the template row), each row's limit,
        group (one spec side at one frequency), margin and point."""
        n_points = cols.size
        to_points = ca.DM(ca.Sparsity.triplet(n_points, n_w, list(range(n_points)),
                                              cols.tolist()), 1.0)
        gdb_pt = ca.mtimes(to_points, gdb_w)
        m = gdb_pt + ca.DM(p_db)
        th = ca.mtimes(to_points, gdeg_w) * (math.pi / 180.0) + ca.DM(p_rad)
        u = 10.0 ** (-m / 20.0)
        t_db = -10.0 * ca.log10(1.0 + 2.0 * u * ca.cos(th) + u * u)  # |T| at every point
        exprs, limits, groups, margins, points, scales = [], [], [], [], [], []
        n_groups = 0
        for spec in problem.specs:
            act = spec.active(omega)
            if spec.kind == "tracking":
                sel = np.flatnonzero(act[cols])
                f_pt = ca.mtimes(ca.DM(ca.Sparsity.triplet(
                    sel.size, max(n_f, 1), list(range(sel.size)),
                    track_index[cols[sel]].tolist()), 1.0), f_mag) if n_f else 0.0
                t_sel = t_db[sel.tolist()]
                up_db = 20.0 * np.log10(spec.upper_mag(omega))
                lo_db = 20.0 * np.log10(spec.lower_mag(omega))
                # the room never takes more than 10 % of the band (it closes at DC)
                room = np.minimum(tracking_margin_db, 0.05 * np.maximum(up_db - lo_db, 0.0))
                # (a start without the room keeps the room it has, like any margin)
                # a band narrower than 1 dB: its rows in units of its width (IPOPT's
                # tolerances and the slack's price are per unit; 10⁻⁵ dB bands far
                # below crossover would otherwise sit inside them)
                width = np.clip(up_db - lo_db, 1e-9, 1.0)
                sides = ((t_sel + f_pt, up_db - room, room, width),
                         (-(t_sel + f_pt), -lo_db - room, room, width))
            elif spec.is_general:
                sel = np.flatnonzero(act[cols])
                e = _general_db(ca, general_terms[spec.name], prow[sel], cols[sel],
                                gdb_pt[sel.tolist()], th[sel.tolist()] - ca.DM(p_rad[sel]))
                sides = ((e, 20.0 * np.log10(spec.upper_mag(omega)) - margin_db,
                          np.full(n_w, margin_db), np.ones(n_w)),)
            else:
                sel = np.flatnonzero(act[cols])
                e = {"stability": t_db, "output_disturbance": t_db - m,
                     "input_disturbance": t_db - m + ca.DM(p_db),
                     "control_effort": t_db - m + gdb_pt}[spec.kind]
                sides = ((e[sel.tolist()], 20.0 * np.log10(spec.upper_mag(omega)) - margin_db,
                          np.full(n_w, margin_db), np.ones(n_w)),)
            group_of_freq = np.cumsum(act) - 1
            for e, limit_w, margin_w, scale_w in sides:
                exprs.append(e)
                limits.append(limit_w[cols[sel]])
                scales.append(scale_w[cols[sel]])
                margins.append(np.broadcast_to(margin_w, (n_w,))[cols[sel]])
                groups.append(group_of_freq[cols[sel]] + n_groups)
                points.append(sel)
                n_groups += int(act.sum())
        def cat(parts, kind=float):
            return np.concatenate(parts).astype(kind) if parts else np.zeros(0, kind)

        expr = ca.vertcat(*exprs)
        return (expr, cat(limits), cat(groups, int), cat(margins), cat(points, int), n_groups,
                ca.Function("excess", [gdb_w, gdeg_w, f], [expr]),
                ca.Function("t", [gdb_w, gdeg_w], [t_db]), cat(scales))

    expr, limit, group, limit_margin, point, n_groups, excess_fun, t_fun, scale = \
        build(cols, p_db, p_rad, plant_rows)
    hint = [_entry_hint(param.to_zpk(x0), e) for e in stability_polys]
    xs_r = ca.SX.sym("xr", n)
    routh_sx = _routh_sx(param, xs_r, float(sign), stability_polys, stability_shift, hint)
    routh = ca.Function("routh", [xs_r], [ca.vertcat(*routh_sx) if routh_sx
                                          else ca.SX(0, 1)])(x)
    n_routh = routh.shape[0]
    slack = ca.MX.sym("slack", n_groups)

    def excess(xv, fv):
        return np.asarray(excess_fun(*g_fun(xv), fv)).reshape(-1) - limit

    def group_max(e):
        out = np.zeros(n_groups)
        np.maximum.at(out, group, e)
        return out

    # a start on a bound (a zero at the top of its range, ζ at its least) moves just
    # inside: the barrier's pull off a bound it sits on would throw the iterate out
    # of the start's basin
    inset = 1e-4 * (np.asarray(ubx, float) - np.asarray(lbx, float))
    x_cur = np.clip(np.asarray(x0, float), lbx + inset, ubx - inset)
    f_cur = np.zeros(n_f)
    f_lo, f_hi = np.full(n_f, -400.0), np.full(n_f, 400.0)
    if shape_prefilter is not None:
        f_cur, f_lo, f_hi = np.asarray(xf0, float), np.asarray(lbf, float), \
            np.asarray(ubf, float)
    elif n_f:
        # start each prefilter magnitude in the middle of its admissible interval
        t0 = np.asarray(t_fun(*g_fun(x_cur))).reshape(-1)
        w_t = np.flatnonzero(track_w)
        up = 20.0 * np.log10(tracking.upper_mag(omega[w_t]))
        lo = 20.0 * np.log10(tracking.lower_mag(omega[w_t]))
        for k, j in enumerate(w_t):
            tj = t0[cols == j]
            f_cur[k] = 0.5 * ((up[k] - tj.max()) + (lo[k] - tj.min()))
    # F's parameters free (lbf = ubf fixes F: the program is then G's alone)
    f_free = shape_prefilter is not None and bool(np.any(f_lo < f_hi))
    # only the points that can bind are kept: within prune_db of their group's
    # worst and at most prune_far_db below the limit at the start, and the pinned
    # ones (the nominal, the plants a dense check found). The dense refinement
    # samples again whatever binds later. (A template boundary of 1,000 plants has
    # some 500 points per frequency; most lie far inside every bound.)
    e0 = excess(x_cur, f_cur)
    worst = np.full(n_groups, -np.inf)
    np.maximum.at(worst, group, e0)
    near = e0 >= np.maximum(worst[group] - prune_db, -prune_far_db)
    keep = pinned.copy()
    keep[point[near]] = True
    if not keep.all():
        cols, p_db, p_rad, pinned = cols[keep], p_db[keep], p_rad[keep], pinned[keep]
        plant_rows = plant_rows[keep]
        expr, limit, group, limit_margin, point, n_groups, excess_fun, t_fun, scale = \
            build(cols, p_db, p_rad, plant_rows)
    n_points = cols.size
    # a group the start violates keeps only the margin the start leaves it, but at
    # least a fifth of its margin: the start is then (nearly) feasible, which keeps
    # IPOPT's small-barrier warm start in its basin, and a solution on the relaxed
    # limit (within IPOPT's constraint tolerance) still holds the spec strictly
    give_group = np.clip(group_max(excess(x_cur, f_cur)), 0.0, None)
    give = np.minimum(give_group[group], 0.8 * limit_margin)
    limit = limit + give
    opts = {
        "ipopt.print_level": 0, "print_time": 0, "ipopt.sb": "yes",
        "ipopt.max_iter": max_iter,
        # quasi-Newton (with F) converges slowly at the end: stop at 1e-4 in
        # log10 khf (0.002 dB), far below what the dense refinement then moves
        "ipopt.tol": 1e-6 if f_free else 1e-8,
        "ipopt.acceptable_tol": 1e-4 if f_free else 1e-6,
        # 15 iterations within the acceptable tolerance before IPOPT stops there
        # (with 5, the joint G and F polish of horowitz_sidi_dcmotor stopped at
        # 91.87 dB for seed 2 while seeds 0 and 1 went on to 91.43 dB; with 15
        # seed 2 reaches 91.43 dB too)
        "ipopt.acceptable_iter": 15,
        # a warm start: a small fixed barrier keeps IPOPT in the start's basin
        # (the adaptive barrier first pushes the iterate away from the active
        # constraints and often lands in a worse local optimum)
        "ipopt.mu_strategy": "monotone", "ipopt.mu_init": 1e-5,
        # keep the start where it is (IPOPT's default push off the bounds moves
        # a root at its range limit by 1 %, which can break a margin at once)
        "ipopt.bound_push": 1e-9, "ipopt.bound_frac": 1e-9,
        # with F's roots in the program the exact Hessian is far from convex
        # and IPOPT regularizes it into tiny steps; quasi-Newton does not stall
        "ipopt.hessian_approximation": "limited-memory" if f_free else "exact",
        **_MUMPS}
    # Constraint generation. IPOPT's time goes into factorizing its KKT system,
    # whose size grows with the rows (the function evaluations are a small part
    # of an iteration), and most points never bind. The program is solved on
    # each group's worst points (at most _WORKING_PER_GROUP) within _WORKING_DB
    # of their limit or of the group's worst at the start; while its solution
    # breaks points left out, each group's worst of those within _WORKING_DB
    # join and it goes on from there, until the solution holds on every sampled
    # point (bench_polish.py --synthesis).
    e0 = excess(x_cur, f_cur)
    worst = group_max(e0)[group]
    near = (e0 >= -_WORKING_DB) | (e0 >= worst - _WORKING_DB)
    # at most _WORKING_PER_GROUP of each group's, its worst first: where the
    # template's responses lie within _WORKING_DB of each other (|T| ≈ 1 below
    # crossover) or along a full band, every point is near and most are redundant
    working = pinned.copy()
    working[point[near & (_rank_in_group(e0, group) < _WORKING_PER_GROUP)]] = True
    if working.sum() > _WORKING_SHARE * n_points:
        working[:] = True  # most points bind: one program on them all
    iterations, status, generation = 0, "unknown", 0
    x_try, f_try = x_cur, f_cur
    # a row is (group, point): its key, to find a working row's limit
    row_key = group.astype(np.int64) * n_points + point
    row_order = np.argsort(row_key)
    while True:
        sub = np.flatnonzero(working)
        w_expr, _, w_group, _, w_point, _, _, _, _ = build(cols[sub], p_db[sub], p_rad[sub],
                                                               plant_rows[sub])
        # the rows of the working points, in build's order: their limits
        w_key = w_group.astype(np.int64) * n_points + sub[w_point]
        w_rows = row_order[np.searchsorted(row_key, w_key, sorter=row_order)]
        pick = ca.DM(ca.Sparsity.triplet(w_rows.size, n_groups, list(range(w_rows.size)),
                                         w_group.tolist()), 1.0)
        g_db_x, g_deg_x = g_fun(x)
        g_all = ca.vertcat(w_expr * ca.DM(1.0 / scale[w_rows]) - ca.mtimes(pick, slack),
                           routh, gdb_w - g_db_x, gdeg_w - g_deg_x)
        ubg = np.concatenate([limit[w_rows] / scale[w_rows], np.full(n_routh, np.inf),
                              np.zeros(2 * n_w)])
        lbg = np.concatenate([np.full(w_rows.size, -np.inf), np.zeros(n_routh + 2 * n_w)])
        nlp = {"x": ca.vertcat(x, gdb_w, gdeg_w, f, slack),
               "f": x[0] + _POLISH_PENALTY * ca.sum1(slack), "g": g_all}
        left = max_seconds - (time.perf_counter() - t_start)
        iter_left = max_iter if max_iter_total is None else \
            max(1, min(max_iter, max_iter_total - iterations))
        solver = ca.nlpsol("polish", "ipopt", nlp, {
            **opts, "ipopt.max_iter": iter_left,
            **({"ipopt.max_wall_time": max(1.0, float(left))} if math.isfinite(left) else {})})
        # slacks start at each group's violation (a feasible start for IPOPT)
        s0 = group_max(excess(x_try, f_try) / scale) + 1e-4
        y0 = np.concatenate([np.asarray(v).reshape(-1) for v in g_fun(x_try)])
        free = np.full(2 * n_w, np.inf)
        res = solver(x0=np.concatenate([x_try, y0, f_try, s0]),
                     lbx=np.concatenate([lbx, -free, f_lo, np.zeros(n_groups)]),
                     ubx=np.concatenate([ubx, free, f_hi, np.full(n_groups, np.inf)]),
                     lbg=lbg, ubg=ubg)
        stats = solver.stats()
        iterations += int(stats.get("iter_count", 0))
        status = str(stats.get("return_status", "unknown"))
        sol = np.asarray(res["x"]).reshape(-1)
        x_try = np.clip(sol[:n], lbx, ubx)
        f_try = np.clip(sol[n + 2 * n_w:n + 2 * n_w + f_cur.size], f_lo, f_hi)
        e = excess(x_try, f_try)
        out = ~working[point]
        # (a solution that holds on every point is optimal on them all: the points
        # left out do not bind)
        if not np.any(out & (e > _HELD_DB * scale)) or \
                time.perf_counter() - t_start > max_seconds or \
                (max_iter_total is not None and iterations >= max_iter_total):
            break
        generation += 1
        if status not in _SOLVED or generation >= _GENERATIONS:
            # the points left out let the iterates wander off where IPOPT does not
            # converge: the program on every point, from the start
            working[:] = True
            x_try, f_try = x_cur, f_cur
            continue
        # each group's worst points left out join (at most _WORKING_PER_GROUP), and
        # the program goes on from its solution
        ej = np.where(out, e, -np.inf)
        join = out & (e >= -_WORKING_DB) & (_rank_in_group(ej, group) < _WORKING_PER_GROUP)
        working[point[join]] = True
    x_cur, f_cur = x_try, f_try
    e_end = excess(x_cur, f_cur)
    viol = group_max(e_end)
    # feasible: every row within 10⁻⁶ of its limit (in its scale), or within 1 % of
    # its margin (IPOPT stops with constraint violations up to its tolerance, which
    # on a 10⁻⁵ dB band's rows exceeds 10⁻⁶; the margin still holds the spec)
    viol_scaled = group_max(e_end / scale - np.maximum(0.0, 0.01 * limit_margin / scale
                                                       - 1e-6))
    zpk = param.to_zpk(x_cur)
    stable = all(_entry_stable(zpk, e) for e in stability_polys)
    return Polished(zpk=zpk, x=x_cur, log10_khf=float(x_cur[0]), status=status,
                    prefilter=shape_prefilter[0].to_zpk(f_cur) if shape_prefilter else None,
                    x_prefilter=f_cur if shape_prefilter else None,
                    iterations=iterations, seconds=time.perf_counter() - t_start,
                    max_violation_db=float(max(0.0, viol.max())) if viol.size else 0.0,
                    n_points=n_points, nominal_stable=stable,
                    n_working=int(working.sum()),
                    max_violation_scaled=float(max(0.0, viol_scaled.max())) if viol.size
                    else 0.0)


@dataclass(frozen=True)
class DCParametrization:
    """A filter by its DC gain and root magnitudes: x = [log10 F(0), log10 a_zeros…,
    log10 b_poles…, (log10 ωn, ζ) zero pairs…, (log10 ωn, ζ) pole pairs…];
    F = F(0)·Π(1 + s/a)·Π(1 + 2ζs/ωn + s²/ωn²) / Π(…). Moving a root then leaves
    |F| below it unchanged (a prefilter's DC gain is pinned by the tracking band)."""

    structure: ControllerStructure

    @property
    def _zpk_param(self) -> Parametrization:
        return Parametrization(self.structure, 1)

    @property
    def n(self) -> int:
        return self._zpk_param.n

    def slices(self) -> dict[str, slice]:
        return self._zpk_param.slices()

    def to_zpk(self, x: np.ndarray) -> ZPK:
        z = self._zpk_param.to_zpk(x)
        scale = np.prod(np.abs(z.poles)) / np.prod(np.abs(z.zeros))
        return ZPK(z.gain * scale, z.zeros, z.poles)

    def bounds(self, w_lo: float, w_hi: float, zeta: tuple[float, float] = (0.2, 1.5),
               dc_db: float = 20.0) -> tuple[np.ndarray, np.ndarray]:
        """Roots in [w_lo, w_hi] rad/s, ζ in ``zeta``, |F(0)| within ±``dc_db``."""
        lo, hi = self._zpk_param.bounds(w_lo, w_hi, zeta)
        lo[0], hi[0] = -dc_db / 20.0, dc_db / 20.0
        return lo, hi

    def of(self, zpk: ZPK) -> np.ndarray:
        x = parameters_of(self._zpk_param, zpk)
        x[0] = math.log10(abs(zpk.gain) * np.prod(np.abs(zpk.zeros)) /
                          np.prod(np.abs(zpk.poles)))
        return x

    def mag_db_sx(self, x, omega: np.ndarray) -> list:
        """casadi SX: 20·log10|F(jω)| at each ω (one frequency's expression, mapped
        over ω like :meth:`Parametrization.loop_sx`)."""
        import casadi as ca

        n_w = len(omega)
        if n_w == 0:
            return []
        sl = self.slices()
        xs = ca.SX.sym("x", self.n)
        w = ca.SX.sym("w")
        mag = 20.0 * xs[0]
        for sign_r, name in ((1.0, "rz"), (-1.0, "rp")):
            for i in range(sl[name].start, sl[name].stop):
                r = w * ca.exp(-_LN10 * xs[i])
                mag += sign_r * 10.0 * ca.log10(1.0 + r * r)
        for sign_r, name in ((1.0, "cz"), (-1.0, "cp")):
            for i in range(sl[name].start, sl[name].stop, 2):
                r = w * ca.exp(-_LN10 * xs[i])
                re = 1.0 - r * r
                im = 2.0 * xs[i + 1] * r
                mag += sign_r * 10.0 * ca.log10(re * re + im * im)
        one = ca.Function("fmag_at", [xs, w], [mag])
        return ca.vertsplit(one.map(n_w)(x, ca.DM(np.asarray(omega, float)).T).T)


def parameters_of(param: Parametrization, zpk: ZPK) -> np.ndarray:
    """The parameter vector x of ``zpk`` in ``param`` (inverse of ``to_zpk``); two real
    roots fill a complex-pair slot as an overdamped pair (ζ ≥ 1)."""
    s = param.structure
    sl = param.slices()
    x = np.zeros(param.n)
    x[0] = math.log10(abs(zpk.gain))
    poles = sorted(np.asarray(zpk.poles, complex), key=abs)[s.integrators:]
    for roots, n_real, real_sl, pair_sl in ((list(zpk.zeros), s.real_zeros, sl["rz"],
                                             sl["cz"]),
                                            (poles, s.real_poles, sl["rp"], sl["cp"])):
        pairs = [(abs(r), -r.real / abs(r)) for r in roots
                 if r.imag > 1e-9 * abs(r)]
        real = sorted(-r.real for r in roots if abs(r.imag) <= 1e-9 * abs(r))
        n_pairs = (pair_sl.stop - pair_sl.start) // 2
        if len(real) < n_real or len(real) + 2 * len(pairs) != n_real + 2 * n_pairs or \
                any(r <= 0 for r in real):
            raise ValueError(f"{zpk} does not have the structure {s.describe()}")
        # the real slots keep the roots whose neighbours are farthest (so that
        # the overdamped pairs join the closest real roots)
        while len(pairs) < n_pairs:
            gaps = np.diff(np.log(real))
            k = int(np.argmin(gaps))
            r1, r2 = real.pop(k), real.pop(k)
            wn = math.sqrt(r1 * r2)
            pairs.append((wn, (r1 + r2) / (2.0 * wn)))
        x[real_sl] = np.log10(real) if n_real else []
        for k, (wn, zeta) in enumerate(pairs):
            x[pair_sl.start + 2 * k] = math.log10(wn)
            x[pair_sl.start + 2 * k + 1] = zeta
    return x

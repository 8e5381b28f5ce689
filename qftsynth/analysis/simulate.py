"""The sampled-data loop in time: a digital G(z), F(z) driving the continuous plant
through a zero-order hold, with the effects of an implementation.

::

    r[k] ─ F(z) ─(+)─ G(z) ─ z^{−d} ─ sat ─ ZOH ─ plant ─┬─ y(t)
                  (−)                                  │
                   └──── quantizer ─ sampler ─ A(s) ───┘

At every sampling instant kT the measurement (the plant output, through the
anti-aliasing filter A(s) if the loop has one) is quantized to the sensor's
step, G and F are advanced one step, and the new control value reaches the
hold d periods later (the computation delay), clipped to the actuator's
limits. Between instants the plant runs on the held input. A linear plant (the
problem's model at one or more parameter rows) is integrated exactly: one
matrix exponential per sub-step, a fractional plant delay split inside the
sub-step as in :mod:`qftsynth.model.sampled`. A nonlinear plant (an ODE right-hand
side and an output map) is integrated by the classical fourth-order
Runge–Kutta method on the same sub-steps, the input held across each.

The continuous output is kept on ``substeps`` points per period, so an
overshoot between the samples shows; ``verify`` of a sampled design uses the
same core for the family's step responses (:func:`hybrid_steps`).

Takes: a Problem (the plant family, ``[sampling]``), a Design with z-plane
roots (``sampling_period`` set). Returns: :class:`Simulation` (time series and
summary numbers, ``figure()``).
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field

import numpy as np

from ..lti.poly import companion, leading_trim
from ..lti.ss import discrete_ss
from ..lti.steps import balance, step_batch
from ..lti.tf import ZPK
from ..model.problem import Problem
from ..model.sampled import expm_batch

__all__ = ["NonlinearPlant", "Simulation", "simulate", "hybrid_steps", "HybridSteps",
           "discrete_ss", "step_horizon", "tracking_horizon"]


@dataclass(frozen=True)
class NonlinearPlant:
    """A plant given by its equations, in place of the linear model.

    rhs : ``rhs(t, x, u) -> dx/dt`` (x a 1-D array, u the held plant input)
    output : ``output(x) -> y``, the measured quantity (before the sensor's
        quantization and the anti-aliasing filter)
    x0 : initial state
    """

    rhs: Callable[[float, np.ndarray, float], np.ndarray]
    output: Callable[[np.ndarray], float]
    x0: Sequence[float]
    name: str = "nonlinear plant"


@dataclass(frozen=True)
class Simulation:
    """One run of the sampled-data loop.

    Attributes
    ----------
    t : ndarray (n_t,) [s]
        The fine grid: ``substeps`` points per period, the sampling instants
        among them.
    y : ndarray (n_t,)
        The continuous plant output on the fine grid.
    u : ndarray (n_t,)
        The plant input (held, after the saturation) on the fine grid.
    t_samples : ndarray (n_k,)
        The sampling instants kT.
    y_samples, measured, u_samples, command, reference : ndarray (n_k,)
        Plant output at kT, the quantized (and filtered) measurement G sees,
        the held input from kT on, G's output before the delay and the
        saturation, the reference r[k].
    states : ndarray (n_t, n_x) or None
        The nonlinear plant's state on the fine grid (None for the linear model).
    """

    t: np.ndarray
    y: np.ndarray
    u: np.ndarray
    t_samples: np.ndarray
    y_samples: np.ndarray
    measured: np.ndarray
    u_samples: np.ndarray
    command: np.ndarray
    reference: np.ndarray
    period: float
    states: np.ndarray | None = None
    saturation: tuple[float, float] | None = None
    quantization: float | None = None
    computation_delay: int = 0
    settling_band: float = 0.05
    notes: tuple[str, ...] = field(default=())

    # -- summary numbers ----------------------------------------------------
    @property
    def final(self) -> float:
        """The output's final value: its mean over the last 5 % of the run."""
        n = max(1, int(round(0.05 * self.y.size)))
        return float(np.mean(self.y[-n:]))

    @property
    def peak_u(self) -> float:
        """max |u| applied to the plant."""
        return float(np.max(np.abs(self.u_samples)))

    @property
    def rms_u(self) -> float:
        return float(np.sqrt(np.mean(self.u_samples ** 2)))

    @property
    def saturated_share(self) -> float:
        """Share of the periods with the command beyond the actuator's limits."""
        if self.saturation is None:
            return 0.0
        lo, hi = self.saturation
        late = _delayed(self.command, self.computation_delay)
        return float(np.mean((late < lo) | (late > hi)))

    @property
    def overshoot_pct(self) -> float:
        """Overshoot of the continuous output above its final value [% of the
        final value]; nan when the final value is 0."""
        return _overshoot(self.y, self.final)

    @property
    def overshoot_samples_pct(self) -> float:
        """The same, seen at the sampling instants only."""
        return _overshoot(self.y_samples, self.final)

    @property
    def settling_time(self) -> float:
        """Last time the continuous output is outside ±settling_band·|final| of
        the final value [s] (0 if never; inf if it is outside at the end)."""
        return _settling(self.t, self.y, self.final, self.settling_band)

    def ripple_u(self, tail: float = 0.25) -> float:
        """Peak-to-peak of the plant input over the last ``tail`` share of the run
        (the steady-state ripple a quantized sensor causes)."""
        n = max(2, int(round(tail * self.u_samples.size)))
        seg = self.u_samples[-n:]
        return float(np.max(seg) - np.min(seg))

    @property
    def bounded(self) -> bool:
        """Every value finite, and nothing grows: over the last quarter of the run
        the output, the input (and the nonlinear plant's state) stay within 1.1
        times their largest magnitude before it (plus 1e-9). A decaying or
        cycling loop passes; an exponential or a ramp does not."""
        series = [self.y, self.u]
        if self.states is not None:
            series += list(self.states.T)
        for s in series:
            if not np.all(np.isfinite(s)):
                return False
            q = int(0.75 * s.size)
            if q < 2:
                continue
            if np.max(np.abs(s[q:])) > 1.1 * np.max(np.abs(s[:q])) + 1e-9:
                return False
        return True

    def summary(self) -> dict:
        """The summary numbers as a dict (for tables and JSON)."""
        return {"peak_u": self.peak_u, "rms_u": self.rms_u, "final": self.final,
                "overshoot_pct": self.overshoot_pct,
                "overshoot_samples_pct": self.overshoot_samples_pct,
                "settling_time": self.settling_time, "ripple_u": self.ripple_u(),
                "saturated_share": self.saturated_share, "bounded": self.bounded}

    def figure(self, *, title: str | None = None, y_label: str = "y", u_label: str = "u"):
        """Output (continuous and at the samples) and plant input against time."""
        from ..mpl import pyplot

        plt = pyplot()
        fig, (ax_y, ax_u) = plt.subplots(2, 1, figsize=(9, 6.5), sharex=True)
        ax_y.plot(self.t, self.y, color="tab:blue", lw=1.2, label="y(t), continuous")
        ax_y.plot(self.t_samples, self.y_samples, ".", color="k", ms=3,
                  label="y at the sampling instants")
        if self.quantization:
            ax_y.step(self.t_samples, self.measured, where="post", color="0.5", lw=0.7,
                      label=f"measured (quantized, step {self.quantization:.3g})")
        if np.any(self.reference != 0):
            ax_y.step(self.t_samples, self.reference, where="post", color="tab:green", lw=0.9,
                      ls="--", label="reference r")
        ax_y.set_ylabel(y_label)
        ax_y.legend(fontsize=7, loc="best")
        ax_u.plot(self.t, self.u, color="tab:orange", lw=1.0, label="u (held)")
        if self.saturation is not None:
            for v in self.saturation:
                if math.isfinite(v):
                    ax_u.axhline(v, color="r", ls=":", lw=0.9)
        ax_u.set_ylabel(u_label)
        ax_u.set_xlabel("t [s]")
        for a in (ax_y, ax_u):
            a.grid(True, alpha=0.3)
        b = "bounded" if self.bounded else "NOT bounded"
        ax_y.set_title(title or f"sampled-data loop, T = {self.period:g} s, d = "
                       f"{self.computation_delay}: peak |u| {self.peak_u:.3g}, {b}", fontsize=10)
        fig.tight_layout()
        return fig


def _delayed(x: np.ndarray, d: int) -> np.ndarray:
    if d == 0:
        return x
    return np.concatenate([np.zeros(d), x[:-d]])


def _overshoot(y: np.ndarray, final: float) -> float:
    if final == 0 or not math.isfinite(final):
        return math.nan
    return float(max(0.0, 100.0 * (np.max(y / final) - 1.0)))


def _settling(t: np.ndarray, y: np.ndarray, final: float, band: float) -> float:
    if not math.isfinite(final):
        return math.inf
    out = np.flatnonzero(np.abs(y - final) > band * abs(final))
    if out.size == 0:
        return 0.0
    if out[-1] == y.size - 1:
        return math.inf
    return float(t[out[-1] + 1])


# -- discrete realizations -------------------------------------------------------


# -- the plant between the samples ------------------------------------------------

@dataclass
class _LinearRows:
    """Rows of one degree, discretized on the sub-step h: x⁺ = Φx + Γ₀w + Γ₁w_prev,
    y = C_y x + D_y w_now, m = C_m x + D_m w_now (measurement through A(s))."""

    phi: np.ndarray
    gam0: np.ndarray
    gam1: np.ndarray
    c_y: np.ndarray
    d_y: np.ndarray
    c_m: np.ndarray
    d_m: np.ndarray
    whole: np.ndarray      # delay in whole sub-steps
    frac: np.ndarray       # and the fraction of one (0 ≤ δ < h)


def _realize_rows(num: np.ndarray, den: np.ndarray):
    """Batched controllable companion realizations (balanced) of proper rows of one
    degree: A (n,m,m), B (n,m), C (n,m), D (n,)."""
    n, m1 = den.shape
    m = m1 - 1
    if num.shape[1] < m1:
        num = np.pad(num, ((0, 0), (m1 - num.shape[1], 0)))
    lead = den[:, :1]
    den_m, num_m = den / lead, num / lead
    dfeed = num_m[:, 0].copy()
    if m == 0:
        return np.zeros((n, 0, 0)), np.zeros((n, 0)), np.zeros((n, 0)), dfeed
    a = companion(den_m)
    b = np.zeros((n, m, 1))
    b[:, 0, 0] = 1.0
    c = (num_m[:, 1:] - dfeed[:, None] * den_m[:, 1:])[:, None, :]
    a, b, c = balance(a, b, c)
    return a, b[:, :, 0], c[:, 0, :], dfeed


def linear_rows(num, den, delay, h, anti_aliasing: ZPK | None) -> _LinearRows:
    a_p, b_p, c_p, d_p = _realize_rows(num, den)
    n, mp = b_p.shape
    if anti_aliasing is not None:
        an, ad = anti_aliasing.num_den()
        a_a, b_a, c_a, d_a = (x[0] for x in _realize_rows(an[None, :], ad[None, :]))
        ma = b_a.size
        m = mp + ma
        a = np.zeros((n, m, m))
        a[:, :mp, :mp] = a_p
        a[:, mp:, :mp] = b_a[None, :, None] * c_p[:, None, :]
        a[:, mp:, mp:] = a_a
        b = np.concatenate([b_p, b_a[None, :] * d_p[:, None]], axis=1)
        c_y = np.concatenate([c_p, np.zeros((n, ma))], axis=1)
        c_m = np.concatenate([d_a * c_p, np.broadcast_to(c_a, (n, ma))], axis=1)
        d_m = d_a * d_p
    else:
        m, a, b, c_y, c_m, d_m = mp, a_p, b_p, c_p, c_p, d_p
    whole = np.floor(delay / h + 1e-12)
    frac = np.clip(delay - whole * h, 0.0, None)
    frac = np.where(frac < 1e-12 * h, 0.0, frac)
    aug = np.zeros((n, m + 1, m + 1))
    aug[:, :m, :m] = a
    aug[:, :m, m] = b
    e1 = expm_batch(aug * (h - frac)[:, None, None])
    e2 = expm_batch(aug * frac[:, None, None])
    phi = e1[:, :m, :m] @ e2[:, :m, :m]
    gam0 = e1[:, :m, m]
    gam1 = np.einsum("nij,nj->ni", e1[:, :m, :m], e2[:, :m, m])
    return _LinearRows(phi, gam0, gam1, c_y, d_p, c_m, d_m, whole.astype(int), frac)


def _run_substeps(plant_rows, g_ss, rf: np.ndarray, n_sub: int, h: float, d: int,
                  saturation, quantization, disturbance: float):
    """The loop for a batch of linear plants of one degree, sub-step by sub-step
    (the obvious, slow form; :func:`_run_lifted` is the fast one, tested equal).

    Returns y (n, n_t), u (n, n_t), y_k (n, n_k), m_k, u_k, v_k."""
    rows: _LinearRows = plant_rows
    n = rows.phi.shape[0]
    ag, bg, cg, dg = g_ss
    n_k = rf.size
    n_t = n_k * n_sub + 1
    lag = rows.whole + (rows.frac > 0)  # sub-steps the held input needs to be remembered
    depth = int(lag.max()) + 2
    hist = np.zeros((n, depth + n_t))  # held input per sub-step; index depth + j
    x = np.zeros((n, rows.phi.shape[1]))
    xg = np.zeros((n, ag.shape[0]))
    y = np.zeros((n, n_t))
    u_fine = np.zeros((n, n_t))
    y_k = np.zeros((n, n_k))
    m_k = np.zeros((n, n_k))
    u_k = np.zeros((n, n_k))
    v_k = np.zeros((n, n_k))
    ar = np.arange(n)
    pending = np.zeros((n, d + 1))  # commands waiting for the hold
    lo, hi = saturation if saturation is not None else (-math.inf, math.inf)

    def w_now(j):  # the (delayed) input the plant sees just after sub-step j starts
        return hist[ar, depth + j - rows.whole - (rows.frac > 0)]

    def w_at(j):  # the input the plant sees during sub-step j (after any fraction)
        return hist[ar, depth + j - rows.whole]

    for k in range(n_k):
        j0 = k * n_sub
        # the measurement at kT sees the input held from kT on only through a
        # direct feedthrough, which the computation delay or a delay in the plant
        # removes (an algebraic loop is refused by the caller)
        meas = np.einsum("ni,ni->n", rows.c_m, x) + rows.d_m * w_now(j0)
        y_k[:, k] = np.einsum("ni,ni->n", rows.c_y, x) + rows.d_y * w_now(j0)
        if quantization:
            meas = quantization * np.round(meas / quantization)
        m_k[:, k] = meas
        e = rf[k] - meas
        v = xg @ cg.T[:, 0] + dg * e if xg.shape[1] else dg * e
        if xg.shape[1]:
            xg = xg @ ag.T + e[:, None] * bg[:, 0][None, :]
        v_k[:, k] = v
        pending = np.concatenate([pending[:, 1:], v[:, None]], axis=1)
        uk = np.clip(pending[:, 0], lo, hi) + disturbance
        u_k[:, k] = uk
        hist[:, depth + j0:depth + j0 + n_sub] = uk[:, None]
        for s in range(n_sub):
            j = j0 + s
            if s:
                y[:, j] = np.einsum("ni,ni->n", rows.c_y, x) + rows.d_y * w_now(j)
            else:
                y[:, j] = y_k[:, k]
            u_fine[:, j] = uk
            w1 = hist[ar, depth + j - rows.whole - 1]
            x = np.einsum("nij,nj->ni", rows.phi, x) + rows.gam0 * w_at(j)[:, None] \
                + rows.gam1 * w1[:, None]
    hist[:, depth + n_t - 1:] = u_k[:, -1:]
    y[:, -1] = np.einsum("ni,ni->n", rows.c_y, x) + rows.d_y * w_now(n_t - 1)
    u_fine[:, -1] = u_k[:, -1]
    return y, u_fine, y_k, m_k, u_k, v_k


@dataclass
class _Lifted:
    """One period of the sub-step model at once, for rows of one degree. With U_q =
    u[k−q] (q = 0 … Q−1) the inputs held over the periods the plant still sees:
    x[k+1] = A·x[k] + Σ_q Λ_q U_q;  y(kT + s·h) = Ψ_s·x[k] + Σ_q M_{s,q} U_q;
    the measurement at kT is Ψm·x[k] + Σ_q Mm_q U_q."""

    a: np.ndarray      # (n, m, m)
    lam: np.ndarray    # (n, m, Q)
    psi: np.ndarray    # (n, N, m)
    mm: np.ndarray     # (n, N, Q)
    psi_m: np.ndarray  # (n, m)
    mm_m: np.ndarray   # (n, Q)


def lift(rows: _LinearRows, n_sub: int) -> _Lifted:
    n, m = rows.gam0.shape
    lag = rows.whole + 1  # sub-steps back the plant may look (δ part)
    q_n = int(np.max(-(-lag // n_sub))) + 1
    # the state part: Φ^s
    phis = np.empty((n, n_sub + 1, m, m))
    phis[:, 0] = np.eye(m)[None]
    for s in range(n_sub):
        phis[:, s + 1] = np.einsum("nij,njk->nik", rows.phi, phis[:, s])
    psi = np.einsum("ni,nsij->nsj", rows.c_y, phis[:, :n_sub])
    psi_m = rows.c_m.copy()
    # the input part: unit held input on period k − q, propagated over the period
    lam = np.zeros((n, m, q_n))
    mm = np.zeros((n, n_sub, q_n))
    mm_m = np.zeros((n, q_n))
    for q in range(q_n):
        def held(j, q=q):  # sub-step j of this period (may be negative: earlier periods)
            period_back = -((j - 0) // n_sub)  # j in [0, N): 0 back; j < 0: earlier
            return (period_back == q).astype(float)

        x = np.zeros((n, m))
        for s in range(n_sub):
            j_now = s - rows.whole - (rows.frac > 0)
            w_now = held(j_now)
            if s == 0:
                mm_m[:, q] = rows.d_m * w_now
            mm[:, s, q] = np.einsum("ni,ni->n", rows.c_y, x) + rows.d_y * w_now
            w_at, w_prev = held(s - rows.whole), held(s - rows.whole - 1)
            x = np.einsum("nij,nj->ni", rows.phi, x) + rows.gam0 * w_at[:, None] \
                + rows.gam1 * w_prev[:, None]
        lam[:, :, q] = x
    return _Lifted(phis[:, n_sub], lam, psi, mm, psi_m, mm_m)


def _run_lifted(lifted: _Lifted, g_ss, rf: np.ndarray, d: int, saturation, quantization,
                disturbance: float, *, keep: int, final: np.ndarray | None = None,
                band: float = 0.05):
    """The loop, one period per step (see :class:`_Lifted`), for a batch of rows.

    Returns a dict: ``y``, ``u`` (keep, n_t) on the fine grid and ``y_k``,
    ``m_k``, ``u_k``, ``v_k`` (keep, n_k) for the first ``keep`` rows; for every
    row the largest y/final (continuous, at the samples), the last fine index
    outside the ±band·final band, peak |u| and the last u (with ``final``)."""
    ag, bg, cg, dg = g_ss
    n, n_sub, q_n = lifted.mm.shape
    n_k = rf.size
    n_t = n_k * n_sub + 1
    m = lifted.a.shape[1]
    x = np.zeros((n, m))
    xg = np.zeros((n, ag.shape[0]))
    uq = np.zeros((n, q_n))
    lo, hi = saturation if saturation is not None else (-math.inf, math.inf)
    keep = min(keep, n)
    y = np.zeros((keep, n_t))
    u = np.zeros((keep, n_t))
    y_k, m_k, u_k, v_k = (np.zeros((keep, n_k)) for _ in range(4))
    v_hist = np.zeros((n, max(d, 1)))  # v[k−d] … v[k−1]
    stats = final is not None
    if stats:
        inv = 1.0 / final
        top = np.full(n, -np.inf)
        top_k = np.full(n, -np.inf)
        last_out = np.full(n, -1)
        peak_u = np.zeros(n)
    direct_u = d == 0 and dg == 0.0
    for k in range(n_k):
        if d > 0:
            uk = np.clip(v_hist[:, 0], lo, hi) + disturbance
        elif direct_u:
            uk = np.clip(xg @ cg[0], lo, hi) + disturbance if xg.shape[1] else \
                np.full(n, np.clip(0.0, lo, hi) + disturbance)
        else:
            uk = None
        meas = np.einsum("ni,ni->n", lifted.psi_m, x) + \
            np.einsum("nq,nq->n", lifted.mm_m[:, 1:], uq[:, :-1])
        if uk is not None:
            meas = meas + lifted.mm_m[:, 0] * uk
        if quantization:
            meas = quantization * np.round(meas / quantization)
        e = rf[k] - meas
        v = xg @ cg[0] + dg * e if xg.shape[1] else dg * e
        if xg.shape[1]:
            xg = xg @ ag.T + e[:, None] * bg[:, 0][None, :]
        if d > 0:
            v_hist = np.concatenate([v_hist[:, 1:], v[:, None]], axis=1)
        if uk is None:
            uk = np.clip(v, lo, hi) + disturbance
        uq = np.concatenate([uk[:, None], uq[:, :-1]], axis=1)
        block = np.einsum("nsi,ni->ns", lifted.psi, x) + np.einsum("nsq,nq->ns", lifted.mm, uq)
        x = np.einsum("nij,nj->ni", lifted.a, x) + np.einsum("niq,nq->ni", lifted.lam, uq)
        j0 = k * n_sub
        y[:, j0:j0 + n_sub] = block[:keep]
        u[:, j0:j0 + n_sub] = uk[:keep, None]
        y_k[:, k], m_k[:, k], u_k[:, k], v_k[:, k] = block[:keep, 0], meas[:keep], \
            uk[:keep], v[:keep]
        if stats:
            rel = block * inv[:, None]
            top = np.maximum(top, rel.max(axis=1))
            top_k = np.maximum(top_k, rel[:, 0])
            out = np.abs(rel - 1.0) > band
            hit = out.any(axis=1)
            if np.any(hit):
                last_out[hit] = j0 + n_sub - 1 - np.argmax(out[hit, ::-1], axis=1)
            peak_u = np.maximum(peak_u, np.abs(uk))
    # the output at the end of the last period
    y_end = _output_after(lifted, x, uq)
    y[:, -1] = y_end[:keep]
    u[:, -1] = u_k[:, -1] if n_k else 0.0
    out = {"y": y, "u": u, "y_k": y_k, "m_k": m_k, "u_k": u_k, "v_k": v_k}
    if stats:
        rel = y_end * inv
        top = np.maximum(top, rel)
        o = np.abs(rel - 1.0) > band
        last_out[o] = n_t - 1
        out.update(top=top, top_k=top_k, last_out=last_out, peak_u=peak_u, u_end=uq[:, 0])
    return out


def lifted_closed_loop(lifted: _Lifted, g_ss, f: ZPK | None, d: int):
    """The step-driven sampled loop without nonlinearities as one autonomous linear
    recursion per row, z[k+1] = Ā·z[k], z = [x, x_G, u[k−1] … u[k−Q+1], v[k−d] …
    v[k−1], x_F, 1] (the constant 1 is the unit step r). Returns Ā (n, M, M), the
    fine outputs' forms Y (n, N, M) (y(kT + s·h) = Y_s·z[k]) and u[k]'s form (n, M)."""
    ag, bg, cg, dg = g_ss
    if f is not None:
        af, bf, cf, df = discrete_ss(f)
    else:
        af, bf, cf, df = np.zeros((0, 0)), np.zeros((0, 1)), np.zeros((1, 0)), 1.0
    n, n_sub, q_n = lifted.mm.shape
    m, ng, nf = lifted.a.shape[1], ag.shape[0], af.shape[0]
    sizes = [m, ng, q_n - 1, d, nf, 1]
    offs = np.concatenate([[0], np.cumsum(sizes)])
    ix, ig, ip, iv, i_f, ic = (slice(offs[i], offs[i + 1]) for i in range(6))
    big = int(offs[-1])

    def unit(i):
        e = np.zeros((n, big))
        e[:, i] = 1.0
        return e

    rf = np.zeros((n, big))
    rf[:, i_f] = cf[0]
    rf[:, ic] = df
    u_form = None
    if d > 0:
        u_form = unit(iv.start)
    elif dg == 0.0:
        u_form = np.zeros((n, big))
        u_form[:, ig] = cg[0]
    meas = np.zeros((n, big))
    meas[:, ix] = lifted.psi_m
    for q in range(1, q_n):
        meas += lifted.mm_m[:, q:q + 1] * unit(ip.start + q - 1)
    if u_form is not None:
        meas += lifted.mm_m[:, :1] * u_form
    e = rf - meas
    v = dg * e
    v[:, ig] += cg[0]
    if u_form is None:
        u_form = v
    us = [u_form] + [unit(ip.start + q - 1) for q in range(1, q_n)]  # U_q = u[k−q]
    a_bar = np.zeros((n, big, big))
    a_bar[:, ix, ix] = lifted.a
    for q in range(q_n):
        a_bar[:, ix] += lifted.lam[:, :, q, None] * us[q][:, None, :]
    a_bar[:, ig, ig] = ag
    a_bar[:, ig] += bg[None, :, 0, None] * e[:, None, :]
    for q in range(q_n - 1):  # u[k−1−q] of the next step is U_q
        a_bar[:, ip.start + q] = us[q]
    for i in range(d):
        a_bar[:, iv.start + i] = unit(iv.start + i + 1) if i < d - 1 else v
    a_bar[:, i_f, i_f] = af
    a_bar[:, i_f, ic] = bf
    a_bar[:, ic, ic] = 1.0
    y = np.zeros((n, n_sub, big))
    y[:, :, ix] = lifted.psi
    for q in range(q_n):
        y += lifted.mm[:, :, q, None] * us[q][:, None, :]
    return a_bar, y, u_form


def _steps_by_powers(a_bar: np.ndarray, y_form: np.ndarray, u_form: np.ndarray, n_k: int,
                     final: np.ndarray, band: float, keep: int, block: int = 32):
    """The autonomous recursion of :func:`lifted_closed_loop` from rest, B periods at a time:
    the outputs of a block are O·z[k] with O = [Y·Ā^j; u·Ā^j] (j < B) formed once,
    and z jumps by Ā^B. Returns the same statistics as :func:`_run_lifted`."""
    n, n_sub, big = y_form.shape
    forms = np.concatenate([y_form, u_form[:, None, :]], axis=1)  # (n, N+1, M)
    blocks = [forms]
    for _ in range(block - 1):
        blocks.append(blocks[-1] @ a_bar)
    o = np.concatenate(blocks, axis=1)  # (n, B·(N+1), M)
    a_b = np.linalg.matrix_power(a_bar, block) if n else a_bar
    z = np.zeros((n, big, 1))
    z[:, -1, 0] = 1.0
    n_t = n_k * n_sub + 1
    inv = 1.0 / final
    top = np.full(n, -np.inf)
    top_k = np.full(n, -np.inf)
    last_out = np.full(n, -1)
    peak_u = np.zeros(n)
    y_keep = np.zeros((keep, n_t))
    u_keep = np.zeros((keep, n_t))
    u_last = np.zeros(n)
    for k0 in range(0, n_k + 1, block):  # one period more: its first output ends the window
        out = (o @ z)[:, :, 0].reshape(n, block, n_sub + 1)
        nb = min(block, n_k + 1 - k0)
        out = out[:, :nb]
        yb = out[:, :, :n_sub]
        ub = out[:, :, n_sub]
        if k0 + nb > n_k:  # the window's end: only the first output of the extra period,
            ub = ub[:, :-1]  # with the last input still held
        yb = yb.reshape(n, -1)[:, :min(nb * n_sub, n_t - k0 * n_sub)]
        j0 = k0 * n_sub
        rel = yb * inv[:, None]
        top = np.maximum(top, rel.max(axis=1))
        top_k = np.maximum(top_k, rel[:, ::n_sub][:, :max(0, min(nb, n_k - k0))].max(
            axis=1, initial=-np.inf))
        o_b = np.abs(rel - 1.0) > band
        hit = o_b.any(axis=1)
        if np.any(hit):
            last_out[hit] = j0 + yb.shape[1] - 1 - np.argmax(o_b[hit, ::-1], axis=1)
        if ub.size:
            peak_u = np.maximum(peak_u, np.abs(ub).max(axis=1))
            u_last = ub[:, -1]
        if keep:
            y_keep[:, j0:j0 + yb.shape[1]] = yb[:keep]
            uu = np.repeat(ub[:keep], n_sub, axis=1)
            w = min(uu.shape[1], n_t - j0)
            u_keep[:, j0:j0 + w] = uu[:, :w]
        z = a_b @ z
    u_keep[:, -1] = u_last[:keep]
    return {"y": y_keep, "u": u_keep, "top": top, "top_k": top_k, "last_out": last_out,
            "peak_u": peak_u, "u_end": u_last}


def _output_after(lifted: _Lifted, x: np.ndarray, uq: np.ndarray) -> np.ndarray:
    """y at the start of the next period, the last input still held (no new sample):
    the sub-step-0 output map with the inputs shifted one period on, the last one
    repeated."""
    nxt = np.concatenate([uq[:, :1], uq[:, :-1]], axis=1)
    return np.einsum("ni,ni->n", lifted.psi[:, 0], x) + np.einsum("nq,nq->n", lifted.mm[:, 0],
                                                                   nxt)


def _prefiltered(f: ZPK | None, r: np.ndarray) -> np.ndarray:
    """F(z) applied to the reference samples (outside the loop)."""
    if f is None:
        return r.astype(float)
    af, bf, cf, df = discrete_ss(f)
    x = np.zeros(af.shape[0])
    out = np.empty(r.size)
    for k, rk in enumerate(r):
        out[k] = (cf @ x)[0] + df * rk if x.size else df * rk
        if x.size:
            x = af @ x + bf[:, 0] * rk
    return out


def _check_algebraic(d: int, dg: float, rows: _LinearRows) -> None:
    if d == 0 and dg != 0 and np.any((rows.d_m != 0) & (rows.whole == 0) & (rows.frac == 0)):
        raise ValueError("the plant has a direct feedthrough (as many zeros as poles, no delay) "
                         "and G(z) too, with no computation delay: the loop would be algebraic "
                         "at every sampling instant; set [sampling] computation_delay = 1")


# -- public entry points ----------------------------------------------------------

def _reference_samples(reference, t_k: np.ndarray) -> np.ndarray:
    if callable(reference):
        return np.array([float(reference(t)) for t in t_k])
    r = np.asarray(reference, float)
    if r.ndim == 0:
        return np.full(t_k.size, float(r))
    if r.shape != t_k.shape:
        raise ValueError(f"reference has {r.size} samples, the run {t_k.size}")
    return r


def _parameter_row(problem, parameters) -> np.ndarray:
    fam = problem.plant
    row = fam.nominal_values()
    if parameters is None:
        return row
    if isinstance(parameters, dict):
        names = fam.names
        for key, value in parameters.items():
            if key not in names:
                raise ValueError(f"unknown parameter {key!r}; the plant has {', '.join(names)}")
            row[names.index(key)] = float(value)
        return row
    row = np.asarray(parameters, float)
    if row.shape != (len(fam.names),):
        raise ValueError(f"parameters: a row of {len(fam.names)} values, got shape {row.shape}")
    return row


def _horizon(problem) -> float:
    from .simulate import step_horizon

    if problem.tracking_spec is not None:
        return step_horizon(problem)
    return 10.0 / float(problem.design_omega.min())


def simulate(problem, design, *, t_final: float | None = None, reference=1.0,
             parameters=None, plant: NonlinearPlant | None = None,
             saturation: float | tuple[float, float] | None = None,
             quantization: float | None = None, computation_delay: int | None = None,
             input_disturbance: float = 0.0, substeps: int = 10,
             settling_band: float = 0.05) -> Simulation:
    """Simulate the sampled-data loop of a digital design (see the module text).

    Parameters
    ----------
    problem : Problem
        Its plant family gives the linear model (at ``parameters``); its
        ``[sampling]`` gives the computation delay and the anti-aliasing filter.
    design : Design with ``sampling_period`` (G and F in z)
    t_final : [s], default: three times the tracking models' settling time
        (as verify's step responses), else 10/(lowest design frequency)
    reference : float (a step at t = 0), a sequence of r[k], or a callable r(t)
    parameters : dict name -> value (others nominal), or a full row; default nominal
    plant : NonlinearPlant, optional, in place of the linear model
    saturation : u limit: ``umax`` for ±umax, or ``(lo, hi)``
    quantization : the sensor's step (the measurement is rounded to a multiple)
    computation_delay : whole periods; default the problem's ``[sampling]`` value
    input_disturbance : a constant added to the plant input (after the saturation)
    substeps : points per period for the plant's integration and the continuous output
    settling_band : for ``settling_time`` (0.05 = 5 %)
    """
    period = design.sampling_period
    if period is None:
        raise ValueError("simulate needs a digital design (G(z), F(z): design.sampling_period "
                         "set); discretize a continuous one first (qftsynth.discretize)")
    dig = problem.digital
    if dig is not None and not math.isclose(dig.period, period, rel_tol=1e-9):
        raise ValueError(f"the design runs at T = {period:g} s, the problem's [sampling] at "
                         f"{dig.period:g} s")
    d = (dig.computation_delay if dig is not None else 0) if computation_delay is None \
        else int(computation_delay)
    if d < 0:
        raise ValueError("computation_delay must be >= 0 periods")
    anti = dig.anti_aliasing if dig is not None else None
    if substeps < 1 or int(substeps) != substeps:
        raise ValueError("substeps must be a whole number >= 1")
    sat = None
    if saturation is not None:
        sat = (-abs(float(saturation)), abs(float(saturation))) \
            if np.ndim(saturation) == 0 else (float(saturation[0]), float(saturation[1]))
        if not sat[0] < sat[1]:
            raise ValueError(f"saturation limits must satisfy lo < hi, got {sat}")
    if quantization is not None and not quantization > 0:
        raise ValueError("quantization must be a step > 0")
    t_final = _horizon(problem) if t_final is None else float(t_final)
    n_k = max(2, int(math.ceil(t_final / period - 1e-9)))
    t_k = period * np.arange(n_k)
    r = _reference_samples(reference, t_k)
    rf = _prefiltered(design.prefilter_zpk, r)
    g_ss = discrete_ss(design.controller_zpk)
    h = period / substeps
    notes = []
    if plant is None:
        row = _parameter_row(problem, parameters)[None, :]
        polys = problem.plant.polynomials(row)
        if polys is None:
            raise ValueError("the plant family has no transfer-function form: pass plant= "
                             "(a NonlinearPlant)")
        num, den = polys
        deg, first = leading_trim(den)
        den = den[:, first[0]:]
        num = num[:, -den.shape[1]:] if num.shape[1] >= den.shape[1] else \
            np.pad(num, ((0, 0), (den.shape[1] - num.shape[1], 0)))
        rows = linear_rows(num, den, problem.plant.delays(row), h, anti)
        _check_algebraic(d, g_ss[3], rows)
        res = _run_lifted(lift(rows, substeps), g_ss, rf, d, sat, quantization,
                          input_disturbance, keep=1)
        y, u, y_k, m_k, u_k, v_k = (res[k][0] for k in ("y", "u", "y_k", "m_k", "u_k", "v_k"))
        states = None
    else:
        y, u, y_k, m_k, u_k, v_k, states = _run_nonlinear(
            plant, g_ss, rf, substeps, h, d, sat, quantization, input_disturbance, anti)
        notes.append("nonlinear plant integrated by RK4 on the sub-steps")
    t = h * np.arange(n_k * substeps + 1)
    return Simulation(t=t, y=y, u=u, t_samples=t_k, y_samples=y_k, measured=m_k,
                      u_samples=u_k, command=v_k, reference=r, period=period,
                      states=states, saturation=sat, quantization=quantization,
                      computation_delay=d, settling_band=settling_band, notes=tuple(notes))


def _run_nonlinear(plant: NonlinearPlant, g_ss, rf, n_sub, h, d, sat, quantization,
                   disturbance, anti: ZPK | None):
    ag, bg, cg, dg = g_ss
    x = np.asarray(plant.x0, float).copy()
    nx = x.size
    if anti is not None:
        an, ad = anti.num_den()
        a_a, b_a, c_a, d_a = (v[0] for v in _realize_rows(an[None, :], ad[None, :]))
    else:
        a_a = np.zeros((0, 0))
        b_a = c_a = np.zeros(0)
        d_a = 1.0
    ma = b_a.size
    # the filter starts in its steady state for the initial output (no start-up transient)
    y0 = float(plant.output(x))
    xa = np.linalg.solve(-a_a, b_a * y0) if ma else np.zeros(0)
    state = np.concatenate([x, xa])

    def f(t, s, uu):
        dx = np.asarray(plant.rhs(t, s[:nx], uu), float)
        if not ma:
            return dx
        return np.concatenate([dx, a_a @ s[nx:] + b_a * float(plant.output(s[:nx]))])

    n_k = rf.size
    n_t = n_k * n_sub + 1
    y = np.zeros(n_t)
    u_fine = np.zeros(n_t)
    states = np.zeros((n_t, nx))
    y_k, m_k, u_k, v_k = (np.zeros(n_k) for _ in range(4))
    xg = np.zeros(ag.shape[0])
    pending = np.zeros(d + 1)
    lo, hi = sat if sat is not None else (-math.inf, math.inf)
    for k in range(n_k):
        yk = float(plant.output(state[:nx]))
        meas = (c_a @ state[nx:] + d_a * yk) if ma else yk
        if quantization:
            meas = quantization * round(meas / quantization)
        y_k[k], m_k[k] = yk, meas
        e = rf[k] - meas
        v = (cg @ xg)[0] + dg * e if xg.size else dg * e
        if xg.size:
            xg = ag @ xg + bg[:, 0] * e
        v_k[k] = v
        pending = np.concatenate([pending[1:], [v]])
        uk = min(max(pending[0], lo), hi) + disturbance
        u_k[k] = uk
        for s in range(n_sub):
            j = k * n_sub + s
            y[j] = float(plant.output(state[:nx]))
            u_fine[j] = uk
            states[j] = state[:nx]
            tj = j * h
            k1 = f(tj, state, uk)
            k2 = f(tj + h / 2, state + h / 2 * k1, uk)
            k3 = f(tj + h / 2, state + h / 2 * k2, uk)
            k4 = f(tj + h, state + h * k3, uk)
            state = state + h / 6 * (k1 + 2 * k2 + 2 * k3 + k4)
            if not np.all(np.isfinite(state)):
                state[:] = np.nan
    y[-1] = float(plant.output(state[:nx]))
    u_fine[-1] = u_k[-1]
    states[-1] = state[:nx]
    return y, u_fine, y_k, m_k, u_k, v_k, states


@dataclass(frozen=True)
class HybridSteps:
    """Unit-step responses of the sampled-data loop for many plant rows.

    t : (n_t,) the fine grid; overshoot_pct, overshoot_samples_pct,
    settling_time, peak_u, u_end, final : (n,) per row; curves_y, curves_u :
    (keep, n_t) of the first ``keep`` rows."""

    t: np.ndarray
    final: np.ndarray
    overshoot_pct: np.ndarray
    overshoot_samples_pct: np.ndarray
    settling_time: np.ndarray
    peak_u: np.ndarray
    u_end: np.ndarray
    curves_y: np.ndarray
    curves_u: np.ndarray
    substeps: int
    n_periods: int


def hybrid_steps(problem, values: np.ndarray, g: ZPK, f: ZPK | None, t_final: float,
                 final: np.ndarray, *, substeps: int = 10, band: float = 0.05,
                 keep: int = 0) -> HybridSteps:
    """Unit-step responses of the sampled-data loop for many plant rows at once
    (the linear model, no saturation or quantization), one period per step of a
    loop over time: the continuous output on ``substeps`` points per period,
    reduced on the fly to overshoot (of the continuous output and at the samples,
    against ``final``, the rows' exact final values), the settling time in the
    ±band band, peak |u|; whole curves for the first ``keep`` rows only."""
    dig = problem.digital
    period = dig.period
    h = period / substeps
    n_k = max(2, int(math.ceil(t_final / period - 1e-9)))
    g_ss = discrete_ss(g)
    num, den = problem.plant.polynomials(values)
    delay = problem.plant.delays(values)
    deg, _ = leading_trim(den)
    n = values.shape[0]
    n_t = n_k * substeps + 1
    t = h * np.arange(n_t)
    width = den.shape[1]
    if num.shape[1] < width:
        num = np.pad(num, ((0, 0), (width - num.shape[1], 0)))
    top = np.zeros(n)
    top_k = np.zeros(n)
    last = np.zeros(n, int)
    peak = np.zeros(n)
    u_end = np.zeros(n)
    keep = min(keep, n)
    cy = np.zeros((keep, n_t))
    cu = np.zeros((keep, n_t))
    chunk = max(1, 2_000_000 // max(1, n_k))  # rows per pass (the loop over time is the cost)
    for dd in np.unique(deg):
        sel_all = np.flatnonzero(deg == dd)
        cut = width - 1 - int(dd)
        for start in range(0, sel_all.size, chunk):
            sel = sel_all[start:start + chunk]
            rows = linear_rows(num[sel, cut:], den[sel, cut:], delay[sel], h, dig.anti_aliasing)
            _check_algebraic(dig.computation_delay, g_ss[3], rows)
            kk = int(np.sum(sel < keep))  # rows ascend: the kept ones come first
            a_bar, y_form, u_form = lifted_closed_loop(lift(rows, substeps), g_ss, f,
                                                 dig.computation_delay)
            res = _steps_by_powers(a_bar, y_form, u_form, n_k, final[sel], band, kk)
            top[sel], top_k[sel], last[sel] = res["top"], res["top_k"], res["last_out"]
            peak[sel], u_end[sel] = res["peak_u"], res["u_end"]
            if kk:
                cy[sel[:kk]], cu[sel[:kk]] = res["y"], res["u"]
    with np.errstate(invalid="ignore"):
        over = np.maximum(0.0, 100.0 * (top - 1.0))
        over_k = np.maximum(0.0, 100.0 * (top_k - 1.0))
    settle = np.where(last < 0, 0.0, np.where(last >= n_t - 1, np.inf,
                                              t[np.minimum(last + 1, n_t - 1)]))
    bad = ~np.isfinite(final) | (final == 0)
    over[bad], over_k[bad], settle[bad] = np.nan, np.nan, np.nan
    return HybridSteps(t, final, over, over_k, settle, peak, u_end, cy, cu, substeps, n_k)


def step_horizon(problem: Problem) -> float:
    """Three times the slower 5 % settling time of the tracking models."""
    return tracking_horizon(problem.tracking_spec, problem.design_omega)


def tracking_horizon(spec, design_omega: np.ndarray) -> float:
    """Three times the slower 5 % settling time of a tracking spec's models [s] (10
    over the lowest design frequency when neither settles)."""
    times = []
    for model in (spec.bound, spec.lower):
        if model.poles.size == 0 or np.any(model.poles.real >= 0):
            continue
        slow = float(np.min(-model.poles.real))
        num, den = model.num_den()
        r = step_batch(num[None, :], den[None, :], 12.0 / slow, 4000)
        if math.isfinite(r.settling_time[0]):
            times.append(float(r.settling_time[0]))
    if not times:
        return 10.0 / float(np.min(design_omega))
    return 3.0 * max(times)

"""Step responses of batches of LTI systems: exact ZOH stepping of companion
realizations, with diagonal balancing so that high-gain loops (coefficients
spanning 1e0…1e16) keep their digits; overshoot, settling and rise times per row.

Takes: coefficient arrays (n_systems, degree + 1), descending powers, or batched
state spaces.  Returns: :class:`StepResult`.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import scipy.linalg

from .poly import companion, leading_trim

__all__ = ["StepResult", "balance", "step_batch", "step_batch_ss", "rise_times"]


def balance(a: np.ndarray, b: np.ndarray, c: np.ndarray, iterations: int = 12):
    """Batched Osborne diagonal balancing: A -> D^-1 A D, B -> D^-1 B, C -> C D."""
    n = a.shape[-1]
    d = np.ones(a.shape[:-1])
    for _ in range(iterations):
        off = np.abs(a) * (1.0 - np.eye(n))[None]
        row = off.sum(axis=2) + np.abs(b[..., 0])
        col = off.sum(axis=1) + np.abs(c[:, 0, :])
        with np.errstate(divide="ignore", invalid="ignore"):
            f = np.sqrt(col / row)
        f = np.where(np.isfinite(f) & (f > 0), f, 1.0)
        f = 2.0 ** np.round(np.log2(f))  # powers of two: exact scaling
        a = a * f[:, :, None] / f[:, None, :]
        b = b * f[:, :, None]
        c = c / f[:, None, :]
        d = d / f
        if np.all(f == 1.0):
            break
    return a, b, c


@dataclass(frozen=True)
class StepResult:
    """Unit-step responses of a batch of SISO systems.

    Attributes
    ----------
    t : ndarray, shape (n_t,) [s]
    final : ndarray, shape (n,)
        H(0) (the final value of a stable system; inf for a pole at 0).
    peak : ndarray, shape (n,)
        max y(t) over the window.
    peak_abs : ndarray, shape (n,)
        max |y(t)| over the window.
    end : ndarray, shape (n,)
        y(t_end).
    settling_time : ndarray, shape (n,) [s]
        Last time |y − final| > tol·|final| (inf if not settled within the window).
    curves : ndarray, shape (n_keep, n_t)
        y(t) of the first ``keep`` systems.
    rise_time : ndarray, shape (n,) [s]
        10–90 % rise time: between the first crossings of 0.1·final and
        0.9·final, each interpolated linearly between its two samples (inf if
        0.9·final is not reached within the window).
    """

    t: np.ndarray
    final: np.ndarray
    peak: np.ndarray
    peak_abs: np.ndarray
    end: np.ndarray
    settling_time: np.ndarray
    curves: np.ndarray
    rise_time: np.ndarray | None = None

    @property
    def overshoot_pct(self) -> np.ndarray:
        with np.errstate(divide="ignore", invalid="ignore"):
            return np.maximum(0.0, (self.peak - self.final) / np.abs(self.final) * 100.0)


def step_batch(num: np.ndarray, den: np.ndarray, t_end: float, n_t: int = 2000, *,
               keep: int = 0, tol: float = 0.05, block: int = 32) -> StepResult:
    """Exact (zero-order-hold) unit-step responses of num/den rows.

    Parameters
    ----------
    num, den : ndarray, shape (n, d+1)
        Same length rows, descending powers, proper (num degree ≤ den degree),
        leading den coefficient nonzero.
    t_end : float [s]
    n_t : int
        Samples in [0, t_end].
    keep : int
        Rows whose whole y(t) is returned.
    tol : float
        Settling band (0.05 = 5 %).
    block : int
        Samples computed together from one state (y at k + j from x_k through
        C·Φ^j, j < block); 1: the plain recursion one sample at a time (the
        reference the blocks are tested against).
    """
    num = np.atleast_2d(np.asarray(num, dtype=float))
    den = np.atleast_2d(np.asarray(den, dtype=float))
    if num.shape[1] < den.shape[1]:
        num = np.pad(num, ((0, 0), (den.shape[1] - num.shape[1], 0)))
    deg, first = leading_trim(den)
    if np.unique(deg).size > 1 or first[0] > 0:
        # rows of different degrees: trim leading zeros group by group
        parts = {}
        for d in np.unique(deg):
            rows = np.flatnonzero(deg == d)
            cut = den.shape[1] - 1 - int(d)
            if np.any(num[rows, :cut] != 0):
                raise ValueError("step_batch: improper system (numerator degree > denominator)")
            kept = int(np.sum(rows < keep))  # rows ascend: the group's kept rows come first
            parts[int(d)] = (rows, step_batch(num[rows, cut:], den[rows, cut:], t_end, n_t,
                                              keep=kept, tol=tol, block=block))
        return _merge_steps(parts, num.shape[0], n_t, keep)
    n, d1 = den.shape
    d = d1 - 1
    if num.shape[1] < d1:
        num = np.pad(num, ((0, 0), (d1 - num.shape[1], 0)))
    t = np.linspace(0.0, t_end, n_t)
    lead = den[:, :1]
    den_m = den / lead
    num_m = num / lead
    dfeed = num_m[:, 0]
    with np.errstate(divide="ignore", invalid="ignore"):
        final = np.where(den_m[:, -1] != 0, num_m[:, -1] / den_m[:, -1],
                         np.copysign(np.inf, num_m[:, -1]))
    if d == 0:
        y = np.repeat(dfeed[:, None], n_t, axis=1)
        return _metrics(t, y, final, keep, tol)
    # controllable canonical form, then balanced
    a = companion(den_m)
    b = np.zeros((n, d, 1))
    b[:, 0, 0] = 1.0
    c = (num_m[:, 1:] - dfeed[:, None] * den_m[:, 1:])[:, None, :]
    return _step_states(a, b, c, dfeed, final, t, keep, tol, block)


def step_batch_ss(a: np.ndarray, b: np.ndarray, c: np.ndarray, d: np.ndarray, t_end: float,
                  n_t: int = 2000, *, keep: int = 0, tol: float = 0.05, block: int = 32
                  ) -> StepResult:
    """Exact (zero-order-hold) unit-step responses of SISO state-space rows.

    Parameters
    ----------
    a, b, c, d : ndarray, shapes (n, nx, nx), (n, nx, 1), (n, 1, nx), (n, 1, 1)
        The systems ẋ = Ax + Bu, y = Cx + Du (one state dimension for all rows).
    t_end, n_t, keep, tol, block
        As :func:`step_batch`.

    Notes
    -----
    The same recursion as :func:`step_batch`, on the given matrices (balanced)
    instead of a companion form of polynomials: a high-order lightly damped
    system keeps its digits. The final value is D − C A⁻¹ B (inf where A is
    singular).
    """
    a = np.asarray(a, dtype=float)
    b = np.asarray(b, dtype=float)
    c = np.asarray(c, dtype=float)
    dfeed = np.asarray(d, dtype=float)[:, 0, 0].copy()
    t = np.linspace(0.0, t_end, n_t)
    if a.shape[1] == 0:
        return _metrics(t, np.repeat(dfeed[:, None], n_t, axis=1), dfeed, keep, tol)
    final = np.full(a.shape[0], np.inf)
    for i in range(a.shape[0]):  # one solve each: a singular row must not stop the others
        try:
            final[i] = dfeed[i] - (c[i] @ np.linalg.solve(a[i], b[i]))[0, 0]
        except np.linalg.LinAlgError:
            pass
    return _step_states(a, b, c, dfeed, final, t, keep, tol, block)


def _step_states(a: np.ndarray, b: np.ndarray, c: np.ndarray, dfeed: np.ndarray,
                 final: np.ndarray, t: np.ndarray, keep: int, tol: float, block: int
                 ) -> StepResult:
    """Step responses of (A, B, C, D) rows, balanced, on the uniform grid ``t``."""
    n, d = a.shape[0], a.shape[1]
    n_t = t.size
    a, b, c = balance(a, b, c)
    dt = t[1] - t[0]
    aug = np.zeros((n, d + 1, d + 1))
    aug[:, :d, :d] = a * dt
    aug[:, :d, d] = b[:, :, 0] * dt
    with np.errstate(all="ignore"):
        e = scipy.linalg.expm(aug)
    phi = e[:, :d, :d]
    gam = e[:, :d, d]
    run = _run_blocks if block > 1 else _run_steps
    peak, peak_abs, y, last_out, curves, cross = run(phi, gam, c[:, 0, :], dfeed, final,
                                                     tol * np.abs(final), n_t, keep, block)
    settling = np.where(last_out < 0, 0.0,
                        np.where(last_out >= n_t - 1, np.inf,
                                 t[np.minimum(last_out + 1, n_t - 1)]))
    settling = np.where(np.isfinite(final), settling, np.inf)
    with np.errstate(invalid="ignore"):  # never reaching 10 %: inf − inf
        rise = np.where(np.isfinite(final) & np.isfinite(cross[1]),
                        (cross[1] - cross[0]) * dt, np.inf)
    return StepResult(t, final, peak, peak_abs, y, settling, curves, rise)


class _Crossings:
    """First crossings of 0.1·final and 0.9·final, in (fractional) samples."""

    def __init__(self, final: np.ndarray, dfeed: np.ndarray) -> None:
        self.sign = np.where(final < 0, -1.0, 1.0)
        self.levels = (0.1 * np.abs(final), 0.9 * np.abs(final))
        self.at = [np.full(final.size, np.inf), np.full(final.size, np.inf)]
        self.prev = dfeed * self.sign  # y before the first sample: only used at k = 0

    def update(self, k0: int, ys: np.ndarray) -> None:
        """``ys`` (n, w): samples k0 … k0 + w − 1."""
        ys = ys * self.sign[:, None]
        ext = np.concatenate([self.prev[:, None], ys], axis=1)
        for i, level in enumerate(self.levels):
            todo = ~np.isfinite(self.at[i])
            if not np.any(todo):
                continue
            hit = ys[todo] >= level[todo, None]
            has = hit.any(axis=1)
            j = np.argmax(hit, axis=1)
            rows = np.flatnonzero(todo)[has]
            j = j[has]
            y1 = ys[rows, j]
            y0 = ext[rows, j]
            with np.errstate(divide="ignore", invalid="ignore"):
                frac = np.where((j + k0 > 0) & (y1 > y0), (level[rows] - y0) / (y1 - y0), 1.0)
            self.at[i][rows] = k0 + j - 1.0 + np.clip(frac, 0.0, 1.0)
            self.at[i][rows] = np.where(j + k0 == 0, 0.0, self.at[i][rows])
        self.prev = ys[:, -1]


def _run_steps(phi, gam, cc, dfeed, final, band, n_t: int, keep: int, block: int):
    """The recursion x_{k+1} = Φ x_k + Γ, y_k = C x_k + D, one sample at a time:
    (peak, peak |y|, last y, last sample outside the band, kept curves)."""
    n, d = gam.shape
    x = np.zeros((n, d))
    peak = np.full(n, -np.inf)
    peak_abs = np.zeros(n)
    last_out = np.full(n, -1)
    curves = np.zeros((min(keep, n), n_t))
    cross = _Crossings(final, dfeed)
    y = dfeed.copy()
    with np.errstate(all="ignore"):
        for k in range(n_t):
            y = np.einsum("ij,ij->i", cc, x) + dfeed
            peak = np.fmax(peak, y)
            peak_abs = np.fmax(peak_abs, np.abs(y))
            outside = ~(np.abs(y - final) <= band)
            last_out = np.where(outside, k, last_out)
            cross.update(k, y[:, None])
            if keep:
                curves[:, k] = y[:keep]
            x = np.einsum("nij,nj->ni", phi, x) + gam
    return peak, peak_abs, y, last_out, curves, cross.at


def _run_blocks(phi, gam, cc, dfeed, final, band, n_t: int, keep: int, block: int):
    """:func:`_run_steps` by blocks of ``block`` samples: y_{k+j} = C Φ^j x_k +
    C (Σ_{i<j} Φ^i) Γ + D for j < block, then x_{k+block} = Φ^block x_k + Σ Φ^i Γ.
    A sample costs d multiplications per system instead of d², and the loop runs
    n_t/block times."""
    n, d = gam.shape
    m = max(1, min(block, n_t))
    cp = np.empty((n, m, d))  # C Φ^j
    hg = np.empty((n, m))      # C (Σ_{i<j} Φ^i) Γ
    row, acc = cc.copy(), np.zeros((n, d))
    with np.errstate(all="ignore"):
        for j in range(m):
            cp[:, j] = row
            hg[:, j] = np.einsum("ni,ni->n", cc, acc)
            acc = np.einsum("nij,nj->ni", phi, acc) + gam
            row = np.einsum("ni,nij->nj", row, phi)
        phi_m = np.linalg.matrix_power(phi, m)
    gam_m = acc
    x = np.zeros((n, d))
    peak = np.full(n, -np.inf)
    peak_abs = np.zeros(n)
    last_out = np.full(n, -1)
    curves = np.zeros((min(keep, n), n_t))
    cross = _Crossings(final, dfeed)
    y = dfeed.copy()
    with np.errstate(all="ignore"):
        for k0 in range(0, n_t, m):
            w = min(m, n_t - k0)
            ys = np.einsum("nmi,ni->nm", cp[:, :w], x) + hg[:, :w] + dfeed[:, None]
            peak = np.fmax(peak, np.max(ys, axis=1))
            peak_abs = np.fmax(peak_abs, np.max(np.abs(ys), axis=1))
            outside = ~(np.abs(ys - final[:, None]) <= band[:, None])
            has = outside.any(axis=1)
            last = k0 + (w - 1) - np.argmax(outside[:, ::-1], axis=1)
            last_out = np.where(has, last, last_out)
            cross.update(k0, ys)
            if keep:
                curves[:, k0:k0 + w] = ys[:keep]
            y = ys[:, w - 1]
            x = np.einsum("nij,nj->ni", phi_m, x) + gam_m
    return peak, peak_abs, y, last_out, curves, cross.at


def _merge_steps(parts: dict, n: int, n_t: int, keep: int) -> StepResult:
    any_part = next(iter(parts.values()))[1]
    out = {name: np.empty(n) for name in ("final", "peak", "peak_abs", "end",
                                          "settling_time", "rise_time")}
    curves = np.zeros((min(keep, n), n_t))
    for rows, res in parts.values():
        for name in out:
            out[name][rows] = getattr(res, name)
        kept = rows[rows < keep]
        curves[kept] = res.curves[:kept.size]
    return StepResult(any_part.t, out["final"], out["peak"], out["peak_abs"], out["end"],
                      out["settling_time"], curves, out["rise_time"])


def _metrics(t: np.ndarray, y: np.ndarray, final: np.ndarray, keep: int, tol: float
             ) -> StepResult:
    band = tol * np.abs(final)
    outside = ~(np.abs(y - final[:, None]) <= band[:, None])
    any_out = outside.any(axis=1)
    last = np.where(any_out, y.shape[1] - 1 - np.argmax(outside[:, ::-1], axis=1), -1)
    settling = np.where(last < 0, 0.0, np.where(last >= t.size - 1, np.inf,
                                                 t[np.minimum(last + 1, t.size - 1)]))
    # a constant output (no states) has no rise: it is at its final value from t = 0
    return StepResult(t, final, y.max(axis=1), np.abs(y).max(axis=1), y[:, -1], settling,
                      y[:keep].copy(), np.zeros(final.size))


def rise_times(t: np.ndarray, curves: np.ndarray, final: np.ndarray) -> np.ndarray:
    """10–90 % rise time of each curve (n, n_t) against its final value (n,), the
    crossings interpolated linearly between samples; inf if 90 % is never reached."""
    cross = _Crossings(np.asarray(final, float), curves[:, 0])
    cross.update(0, curves)
    dt = t[1] - t[0] if t.size > 1 else 0.0
    return (cross.at[1] - cross.at[0]) * dt

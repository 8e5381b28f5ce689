"""Exact zero-order-hold equivalents of plant samples (sampled-data QFT, CONTRACT §5).

A digital controller drives the continuous plant through a zero-order hold
(ZOH) and reads its output at the sampling instants. What it sees is the
discrete transfer function

    P_d(z) = (1 − z⁻¹)·Z{P(s)/s},

exact at the sampling instants. A plant delay τ = kT + δ (k whole periods,
0 ≤ δ < T) is handled exactly, not rounded: over one period the held input
reaches the plant as u[i−k−1] for the first δ seconds and u[i−k] for the rest,
so with Φ = e^{AT},

    x[i+1] = Φ·x[i] + Γ₁·u[i−k−1] + Γ₀·u[i−k],
    Γ₀ = ∫₀^{T−δ} e^{Aσ} dσ·B,   Γ₁ = e^{A(T−δ)}·∫₀^{δ} e^{Aσ} dσ·B

(the modified z-transform; Franklin, Powell, Workman, "Digital Control of
Dynamic Systems", 3rd ed., §4.3.4). Both integrals are blocks of one matrix
exponential of the augmented matrix [[A, B], [0, 0]] (Van Loan 1978), computed
for every plant sample at once (:func:`expm_batch`).

Takes: continuous numerator/denominator rows (descending powers of s), delays,
the period. Returns: numerator/denominator rows in descending powers of z.

References
----------
Franklin, G. F., Powell, J. D., Workman, M. L. (1998). Digital Control of
Dynamic Systems, 3rd ed., Addison-Wesley (ZOH equivalent with a fractional
delay, the modified z-transform).
Van Loan, C. F. (1978). Computing integrals involving the matrix exponential.
IEEE Trans. Automat. Control 23(3), 395-404.
"""

from __future__ import annotations

import numpy as np

from ..errors import SpecError
from ..lti.poly import companion, leading_trim
from ..lti.steps import balance
from ..lti.tf import ZPK, polymul_rows
from .plant import PlantFamily, PlantResponse, horner

__all__ = ["zoh_rows", "poly_rows", "expm_batch", "SampledPlant"]

_MEMO_ROWS = 500_000


class SampledPlant(PlantFamily):
    """What a digital controller at period T sees of a continuous plant family:
    the ZOH equivalent of each sample, P_d(z)·z^{−d} (CONTRACT §5).

    Parameters
    ----------
    continuous : PlantFamily with coefficient polynomials (an ExpressionPlant, or a
        CallablePlant returning transfer functions); its delays are discretized
        exactly.
    period : T [s] > 0
    computation_delay : d, whole periods between sampling and the new output
    anti_aliasing : ZPK, optional
        A continuous filter A(s) before the sampler, in cascade with the plant
        (discretized with it: P_d = (1 − z⁻¹)·Z{A·P/s}).

    ``polynomials`` gives z-domain rows (descending powers of z) and ``response``
    P_d(e^{jωT}) (ω in rad/s, up to π/T); ``delays`` are zero (they are in P_d).
    The z-domain rows of every sample asked for are kept (up to 500,000: the
    templates, the bounds, the verification and the box search ask for the same
    samples again and again).
    """

    def __init__(self, continuous: PlantFamily, period: float, *, computation_delay: int = 0,
                 anti_aliasing: ZPK | None = None) -> None:
        if not isinstance(continuous, PlantFamily):
            raise SpecError("SampledPlant needs a continuous PlantFamily")
        period = float(period)
        if not np.isfinite(period) or period <= 0:
            raise SpecError(f"sampling period must be finite and > 0 s, got {period:g}",
                            table="sampling", key="period")
        if int(computation_delay) != computation_delay or computation_delay < 0:
            raise SpecError("computation_delay must be a whole number of periods >= 0, got "
                            f"{computation_delay!r}", table="sampling", key="computation_delay")
        self.continuous = continuous
        self.parameters = continuous.parameters
        self.period = period
        self.computation_delay = int(computation_delay)
        self.anti_aliasing = anti_aliasing
        self._memo: dict[bytes, tuple[np.ndarray, np.ndarray]] = {}  # z rows by sample

    def polynomials(self, values: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        values = np.atleast_2d(np.asarray(values, float))
        keys = [row.tobytes() for row in values]
        missing = [i for i, k in enumerate(keys) if k not in self._memo]
        if missing:
            rows = values[np.array(missing)]
            nz, dz = self._discretize(rows)
            if len(self._memo) + len(missing) > _MEMO_ROWS:
                self._memo.clear()
            for i, a, b in zip(missing, nz, dz, strict=True):
                self._memo[keys[i]] = (a, b)
        got = [self._memo[k] for k in keys]
        width = max(a.size for a, _ in got)
        nz = np.zeros((len(got), width))
        dz = np.zeros((len(got), width))
        for i, (a, b) in enumerate(got):  # leading zeros where a row's degree is lower
            nz[i, width - a.size:] = a
            dz[i, width - b.size:] = b
        return nz, dz

    def _discretize(self, values: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        polys = self.continuous.polynomials(values)
        if polys is None:
            raise SpecError("a sampled-data problem needs the plant as a transfer function "
                            "(coefficient polynomials); this plant family has none")
        num, den = polys
        if self.anti_aliasing is not None:
            an, ad = self.anti_aliasing.num_den()
            num, den = polymul_rows(num, an), polymul_rows(den, ad)
        nz, dz = zoh_rows(num, den, self.period, self.continuous.delays(values))
        if self.computation_delay:
            d = self.computation_delay
            nz = np.pad(nz, ((0, 0), (d, 0)))
            dz = np.pad(dz, ((0, 0), (0, d)))  # times z^d
        return nz, dz

    def zero_at_one(self, values: np.ndarray) -> np.ndarray:
        """Per row: True when P_d has an exact zero at z = 1, i.e. P(0) = 0 (the
        continuous numerator has a factor s, the denominator none). Then
        P_d(1) = P(0)·A(0) = 0 exactly, a zero the rows hold only to rounding: the
        w-plane and z-plane root tests use this to cancel it against an
        integrator of G as the continuous check cancels s against s."""
        from ..lti.poly import trailing_zeros

        polys = self.continuous.polynomials(np.atleast_2d(np.asarray(values, float)))
        if polys is None:
            return np.zeros(np.atleast_2d(values).shape[0], bool)
        num, den = polys
        return (trailing_zeros(num) > 0) & (trailing_zeros(den) == 0)

    def response(self, values: np.ndarray, omega: np.ndarray, *, n_jobs: int = 1
                 ) -> PlantResponse:
        """P_d(e^{jωT}) for parameter rows ``values`` at ``omega`` [rad/s]."""
        nz, dz = self.polynomials(values)
        z = np.exp(1j * np.asarray(omega, float) * self.period)[None, :]
        return PlantResponse(horner(nz, z), horner(dz, z))

    def lti(self, values: np.ndarray):
        """python-control discrete transfer function (dt = T) of one row."""
        import control

        from ..lti.tf import strip_leading_zeros

        nz, dz = self.polynomials(np.atleast_2d(values)[:1])
        return control.tf(strip_leading_zeros(nz[0]), strip_leading_zeros(dz[0]), self.period)

    def validate(self, values: np.ndarray) -> None:
        self.continuous.validate(values)


# Padé 13 coefficients and its 1-norm threshold (Higham 2005, Table 10.2)
_PADE13 = (64764752532480000.0, 32382376266240000.0, 7771770303897600.0,
           1187353796428800.0, 129060195264000.0, 10559470521600.0, 670442572800.0,
           33522128640.0, 1323241920.0, 40840800.0, 960960.0, 16380.0, 182.0, 1.0)
_THETA13 = 5.371920351148152


def expm_batch(a: np.ndarray) -> np.ndarray:
    """e^A of every matrix of the stack a (n, m, m): scaling and squaring with the
    degree-13 Padé approximant (Higham 2005, "The scaling and squaring method
    for the matrix exponential revisited", SIAM J. Matrix Anal. Appl. 26(4)),
    vectorized over the stack (scipy.linalg.expm takes a stack but works matrix by
    matrix; `python benchmarks/bench_sampled.py` compares the two). Matrices with
    the same number of squarings go together."""
    a = np.asarray(a, float)
    n, m, _ = a.shape
    out = np.empty_like(a)
    norm = np.abs(a).sum(axis=1).max(axis=-1)  # 1-norm
    with np.errstate(divide="ignore"):
        squarings = np.maximum(0, np.ceil(np.log2(norm / _THETA13))).astype(int)
    squarings[~np.isfinite(norm)] = 0
    eye = np.eye(m)[None]
    b = _PADE13
    for k in np.unique(squarings):
        rows = np.flatnonzero(squarings == k)
        x = a[rows] / 2.0 ** k
        x2 = x @ x
        x4 = x2 @ x2
        x6 = x4 @ x2
        u = x @ (x6 @ (b[13] * x6 + b[11] * x4 + b[9] * x2) + b[7] * x6 + b[5] * x4
                 + b[3] * x2 + b[1] * eye)
        v = x6 @ (b[12] * x6 + b[10] * x4 + b[8] * x2) + b[6] * x6 + b[4] * x4 \
            + b[2] * x2 + b[0] * eye
        r = np.linalg.solve(v - u, v + u)
        for _ in range(int(k)):
            r = r @ r
        out[rows] = r
    return out


def poly_rows(roots: np.ndarray) -> np.ndarray:
    """Monic polynomials (descending) with the given roots, row by row:
    (n, m) complex roots -> (n, m + 1) real coefficients (conjugate pairs
    assumed)."""
    roots = np.atleast_2d(roots)
    out = np.ones((roots.shape[0], 1), dtype=complex)
    for j in range(roots.shape[1]):
        out = np.concatenate([out, np.zeros((out.shape[0], 1))], axis=1) \
            - roots[:, j:j + 1] * np.concatenate([np.zeros((out.shape[0], 1)), out], axis=1)
    return out.real


def zoh_rows(num: np.ndarray, den: np.ndarray, period: float,
             delay: np.ndarray | float = 0.0) -> tuple[np.ndarray, np.ndarray]:
    """The exact ZOH equivalents P_d(z) of num/den·e^{−s·delay}, row by row.

    Parameters
    ----------
    num, den : ndarray (n, ·), descending powers of s, proper (deg num ≤ deg den),
        den not identically zero.
    period : T [s] > 0
    delay : [s] ≥ 0, one per row or one for all

    Returns
    -------
    (num_z, den_z) : ndarray (n, w) each, descending powers of z, the same width
        (leading zeros where a row's degree is lower); den_z monic.
    """
    num = np.atleast_2d(np.asarray(num, float))
    den = np.atleast_2d(np.asarray(den, float))
    n = den.shape[0]
    if num.shape[0] != n:
        num = np.broadcast_to(num, (n, num.shape[1]))
    delay = np.broadcast_to(np.asarray(delay, float), (n,))
    whole = np.floor(delay / period + 1e-12)
    frac = np.clip(delay - whole * period, 0.0, None)
    frac = np.where(frac < 1e-12 * period, 0.0, frac)
    whole = whole.astype(int)
    deg, _ = leading_trim(den)
    parts = []
    for d in np.unique(deg):
        for has_frac in (False, True):
            rows = np.flatnonzero((deg == d) & ((frac > 0) == has_frac))
            if rows.size == 0:
                continue
            cut = den.shape[1] - 1 - int(d)
            nd = num[rows]
            if nd.shape[1] < den.shape[1]:
                nd = np.pad(nd, ((0, 0), (den.shape[1] - nd.shape[1], 0)))
            if np.any(nd[:, :cut] != 0):
                raise ValueError("zoh_rows: improper plant (numerator degree > denominator)")
            nz, dz = _zoh_block(nd[:, cut:], den[rows, cut:], period,
                                frac[rows] if has_frac else None)
            parts.append((rows, nz, dz))
    # z^{-k} of the whole periods, then one common width
    width = max(p[2].shape[1] + int(whole[p[0]].max()) for p in parts)
    num_z = np.zeros((n, width))
    den_z = np.zeros((n, width))
    for rows, nz, dz in parts:
        for i, r in enumerate(rows):
            k = int(whole[r])
            dd = np.concatenate([dz[i], np.zeros(k)])  # times z^k
            den_z[r, width - dd.size:] = dd
            num_z[r, width - nz.shape[1]:] = nz[i]
    return num_z, den_z


def _zoh_block(num: np.ndarray, den: np.ndarray, period: float, frac: np.ndarray | None
               ) -> tuple[np.ndarray, np.ndarray]:
    """ZOH equivalents of rows of one degree m (leading den coefficient nonzero),
    with a fractional delay 0 < δ < T per row, or none."""
    n, m1 = den.shape
    m = m1 - 1
    lead = den[:, :1]
    den_m, num_m = den / lead, num / lead
    dfeed = num_m[:, 0]
    if m == 0:  # a static gain: the hold changes nothing but the fractional delay
        if frac is None:
            return dfeed[:, None], np.ones((n, 1))
        return np.stack([np.zeros(n), dfeed], axis=1), np.stack([np.ones(n), np.zeros(n)], axis=1)
    a = companion(den_m)
    b = np.zeros((n, m, 1))
    b[:, 0, 0] = 1.0
    c = (num_m[:, 1:] - dfeed[:, None] * den_m[:, 1:])[:, None, :]
    a, b, c = balance(a, b, c)
    aug = np.zeros((n, m + 1, m + 1))
    aug[:, :m, :m] = a
    aug[:, :m, m] = b[:, :, 0]
    if frac is None:
        e = expm_batch(aug * period)
        phi, gam = e[:, :m, :m], e[:, :m, m:]
        # x[i+1] = Φx + Γu, y = Cx + Du
        pa, ga, ca, da = phi, gam, c, dfeed
    else:
        e1 = expm_batch(aug * (period - frac)[:, None, None])
        e2 = expm_batch(aug * frac[:, None, None])
        phi = e1[:, :m, :m] @ e2[:, :m, :m]
        gam0 = e1[:, :m, m:]
        gam1 = e1[:, :m, :m] @ e2[:, :m, m:]
        # state [x; u_prev]: x[i+1] = Φx + Γ₁u_prev + Γ₀u, u_prev[i+1] = u,
        # y = Cx + D·u_prev (the output at iT still sees the previous input)
        pa = np.zeros((n, m + 1, m + 1))
        pa[:, :m, :m] = phi
        pa[:, :m, m:] = gam1
        ga = np.zeros((n, m + 1, 1))
        ga[:, :m] = gam0
        ga[:, m, 0] = 1.0
        ca = np.concatenate([c, dfeed[:, None, None]], axis=2)
        da = np.zeros(n)
    # SISO: C(zI − Φ)⁻¹Γ = [det(zI − Φ + ΓC) − det(zI − Φ)] / det(zI − Φ)
    den_z = poly_rows(np.linalg.eigvals(pa))
    closed = poly_rows(np.linalg.eigvals(pa - ga @ ca))
    num_z = closed - den_z + da[:, None] * den_z
    return num_z, den_z

"""Factored transfer functions used inside qftsynth.

Users see python-control objects; inside, controllers, prefilters and spec
weights are kept factored (gain, zeros, poles) because polynomial
coefficients of high-gain controllers span many decades and lose digits.
:class:`ZPK` is only that factored form plus evaluation helpers; it is not a
general LTI class.

Takes: numbers, ``{num, den}`` coefficient lists, ``{gain, zeros, poles}``
or ``control.TransferFunction``.  Returns: :class:`ZPK`.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

__all__ = ["ZPK", "polymul_rows", "strip_leading_zeros", "zpk_product"]


def strip_leading_zeros(coeffs: np.ndarray) -> np.ndarray:
    """Drop exactly-zero leading coefficients (descending powers); keep at least one."""
    coeffs = np.atleast_1d(np.asarray(coeffs, dtype=float))
    nz = np.flatnonzero(coeffs != 0.0)
    if nz.size == 0:
        return coeffs[-1:] * 0.0
    return coeffs[nz[0]:]


def polymul_rows(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Multiply polynomials row by row (descending powers).

    a : (n, da) or (da,), b : (n, db) or (db,); returns (n, da + db - 1).
    """
    a2 = np.atleast_2d(a)
    b2 = np.atleast_2d(b)
    n = max(a2.shape[0], b2.shape[0])
    dtype = np.result_type(a2, b2)
    out = np.zeros((n, a2.shape[1] + b2.shape[1] - 1), dtype=dtype)
    for i in range(b2.shape[1]):
        out[:, i:i + a2.shape[1]] += a2 * b2[:, i:i + 1]
    return out


def _as_roots(values: object) -> np.ndarray:
    arr = np.asarray(values, dtype=complex).reshape(-1)
    return arr


@dataclass(frozen=True)
class ZPK:
    """G(s) = gain · Π(s − z) / Π(s − p).

    Attributes
    ----------
    gain : float
        Equals the high-frequency gain lim s^r G(s), r = #poles − #zeros.
    zeros, poles : ndarray of complex, shape (n_zeros,), (n_poles,)
        Complex roots come in conjugate pairs.
    """

    gain: float
    zeros: np.ndarray = field(default_factory=lambda: np.zeros(0, complex))
    poles: np.ndarray = field(default_factory=lambda: np.zeros(0, complex))

    def __post_init__(self) -> None:
        object.__setattr__(self, "gain", float(self.gain))
        object.__setattr__(self, "zeros", _as_roots(self.zeros))
        object.__setattr__(self, "poles", _as_roots(self.poles))
        if not np.isfinite(self.gain):
            raise ValueError("ZPK gain must be finite")
        for name in ("zeros", "poles"):
            roots = getattr(self, name)
            if not np.all(np.isfinite(roots)):
                raise ValueError(f"ZPK {name} must be finite")
            if not _conjugate_closed(roots):
                raise ValueError(f"ZPK {name} must come in complex-conjugate pairs")

    # -- constructors -------------------------------------------------------
    @classmethod
    def constant(cls, value: float) -> ZPK:
        return cls(float(value))

    @classmethod
    def from_coeffs(cls, num: object, den: object) -> ZPK:
        """From coefficient lists in descending powers of s."""
        n = strip_leading_zeros(np.asarray(num, dtype=float))
        d = strip_leading_zeros(np.asarray(den, dtype=float))
        if d[0] == 0.0:
            raise ValueError("denominator is identically zero")
        if n[0] == 0.0:
            return cls(0.0)
        zeros = _roots(n)
        poles = _roots(d)
        return cls(n[0] / d[0], zeros, poles)

    @classmethod
    def from_control(cls, sys: object) -> ZPK:
        """From a SISO ``control.TransferFunction`` (or anything ``control.tf`` accepts)."""
        import control

        tf = control.tf(sys)
        if tf.ninputs != 1 or tf.noutputs != 1:
            raise ValueError("only SISO transfer functions are supported")
        if getattr(tf, "dt", 0) not in (0, None):
            raise ValueError("only continuous-time transfer functions are supported")
        return cls.from_coeffs(np.asarray(tf.num[0][0], dtype=float),
                               np.asarray(tf.den[0][0], dtype=float))

    # -- properties ---------------------------------------------------------
    @property
    def relative_degree(self) -> int:
        return int(self.poles.size - self.zeros.size)

    @property
    def is_proper(self) -> bool:
        return self.relative_degree >= 0

    @property
    def high_frequency_gain(self) -> float:
        return self.gain

    def num_den(self) -> tuple[np.ndarray, np.ndarray]:
        """Real coefficient arrays (descending powers)."""
        num = self.gain * np.real(np.poly(self.zeros)) if self.zeros.size else np.array(
            [self.gain])
        den = np.real(np.poly(self.poles)) if self.poles.size else np.array([1.0])
        return np.atleast_1d(num), np.atleast_1d(den)

    def to_control(self):
        """Return a ``control.TransferFunction``."""
        import control

        num, den = self.num_den()
        return control.tf(num, den)

    # -- evaluation ---------------------------------------------------------
    def num_den_at(self, s: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Numerator and denominator values at complex ``s`` (any shape), kept apart
        so that poles on the grid give a zero denominator instead of inf."""
        s = np.asarray(s, dtype=complex)
        num = np.full(s.shape, self.gain, dtype=complex)
        for z in self.zeros:
            num = num * (s - z)
        den = np.ones(s.shape, dtype=complex)
        for p in self.poles:
            den = den * (s - p)
        return num, den

    def __call__(self, s: np.ndarray) -> np.ndarray:
        num, den = self.num_den_at(s)
        with np.errstate(divide="ignore", invalid="ignore"):
            return num / den

    def freqresp(self, omega: np.ndarray) -> np.ndarray:
        """G(jω) for ``omega`` [rad/s]."""
        return self(1j * np.asarray(omega, dtype=float))

    def mag(self, omega: np.ndarray) -> np.ndarray:
        return np.abs(self.freqresp(omega))

    def to_dict(self) -> dict:
        """design.json form: roots as [re, im] pairs."""
        return {
            "gain": self.gain,
            "zeros": [[float(z.real), float(z.imag)] for z in _ordered(self.zeros)],
            "poles": [[float(p.real), float(p.imag)] for p in _ordered(self.poles)],
        }

    def describe(self, var: str = "s") -> str:
        """Readable zpk text, e.g. ``5.5e5 (s+42) / ((s+123.5)^2 + 213.9^2)``
        (``var="z"`` for a digital controller's z-plane roots)."""
        def factors(roots: np.ndarray) -> list[str]:
            out = []
            for r in _ordered(roots):
                if abs(r.imag) > 0 and r.imag < 0:
                    continue
                if r.imag > 0:
                    out.append(f"({var}^2 {_signed(-2 * r.real)}{var} + {abs(r) ** 2:.6g})")
                elif r.real == 0:
                    out.append(var)
                else:
                    out.append(f"({var} {_signed(-r.real)})")
            return out
        num = " ".join(factors(self.zeros)) or "1"
        den = " ".join(factors(self.poles)) or "1"
        return f"{self.gain:.6g} · {num} / {den}" if den != "1" else f"{self.gain:.6g} · {num}"

    def describe_time_constant(self) -> str:
        """Time-constant (Bode) form: K · Π(s/z+1) / Π(s/p+1), with integrators as s^-k."""
        k = self.gain
        parts_n, parts_d = [], []
        for roots, parts, sign in ((self.zeros, parts_n, 1), (self.poles, parts_d, -1)):
            for r in _ordered(roots):
                if r.imag < 0:
                    continue
                if r == 0:
                    parts.append("s")
                elif r.imag > 0:
                    wn = abs(r)
                    zeta = -r.real / wn
                    parts.append(f"(s^2/{wn:.6g}^2 + 2·{zeta:.4g}s/{wn:.6g} + 1)")
                    k *= wn ** 2 if sign > 0 else 1.0 / wn ** 2
                else:
                    parts.append(f"(s/{-r.real:.6g} + 1)" if r.real < 0
                                 else f"(1 - s/{r.real:.6g})")
                    k *= abs(r.real) if sign > 0 else 1.0 / abs(r.real)
        num = " ".join(parts_n) or "1"
        den = " ".join(parts_d) or "1"
        return f"{k:.6g} · {num} / {den}"


def _signed(x: float) -> str:
    return f"+ {x:.6g}" if x >= 0 else f"- {-x:.6g}"


def _ordered(roots: np.ndarray) -> list[complex]:
    return sorted((complex(r) for r in roots), key=lambda r: (abs(r), r.real, -r.imag))


def _roots(coeffs: np.ndarray) -> np.ndarray:
    roots = np.roots(coeffs) if coeffs.size > 1 else np.zeros(0, complex)
    return _pair_conjugates(roots)


def _pair_conjugates(roots: np.ndarray, tol: float = 1e-9) -> np.ndarray:
    """Make nearly-real roots exactly real and pairs exactly conjugate."""
    roots = np.asarray(roots, dtype=complex)
    out = []
    for r in roots:
        scale = max(abs(r), 1.0)
        if abs(r.imag) <= tol * scale:
            out.append(complex(r.real, 0.0))
        elif r.imag > 0:
            out.append(r)
            out.append(r.conjugate())
    out_arr = np.array(out, dtype=complex)
    if out_arr.size != roots.size:  # pairing failed (numerically unpaired roots): keep as is
        return roots
    return out_arr


def _conjugate_closed(roots: np.ndarray) -> bool:
    if roots.size == 0:
        return True
    pos = np.sort_complex(roots[roots.imag > 0])
    neg = np.sort_complex(np.conj(roots[roots.imag < 0]))
    if pos.size != neg.size:
        return False
    scale = np.maximum(np.abs(pos), 1.0)
    return bool(np.all(np.abs(pos - neg) <= 1e-6 * scale))


def zpk_product(a: ZPK, b: ZPK, power: int = 1) -> ZPK:
    """a·b^power (power may be negative: b's zeros become poles), roots concatenated,
    nothing cancelled."""
    if power == 0:
        return a
    zb, pb = (b.zeros, b.poles) if power > 0 else (b.poles, b.zeros)
    k = abs(power)
    return ZPK(a.gain * b.gain ** power, np.concatenate([a.zeros, *([zb] * k)]),
               np.concatenate([a.poles, *([pb] * k)]))

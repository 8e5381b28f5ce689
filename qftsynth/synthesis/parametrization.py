"""The controller's coordinates: the vectors the loop-shaping NLPs solve for.

x = [log10 |gain|, log10 of each real root's magnitude, (log10 ωn, ζ) of each
complex pair]; integrators are fixed at s = 0. :class:`Parametrization` maps x
to the controller G (zpk, the sign apart) and back, gives the box of x and
casadi expressions of the nominal loop's magnitude and phase and of G's
polynomials; :class:`DCParametrization` does the same for a prefilter F by its
DC gain. Log-scaled roots keep the NLPs well conditioned over decades.

Takes: ControllerStructure, a vector x or a ZPK.  Returns: ZPK, x, casadi
expressions.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from ..lti.tf import ZPK, polymul_rows
from ..model.problem import ControllerStructure

__all__ = ["Parametrization", "DCParametrization", "parameters_of", "polymul_sx",
           "unit_gain_polys"]

_LN10 = math.log(10.0)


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
                    num = polymul_sx(num, [1.0, a])
                else:
                    den = polymul_sx(den, [1.0, a])
        for name, target in (("cz", "num"), ("cp", "den")):
            for i in range(sl[name].start, sl[name].stop, 2):
                wn = ca.exp(_LN10 * x[i])
                quad = [1.0, 2.0 * x[i + 1] * wn, wn * wn]
                if target == "num":
                    num = polymul_sx(num, quad)
                else:
                    den = polymul_sx(den, quad)
        return num, den


def unit_gain_polys(param: Parametrization, roots: np.ndarray, sign
                    ) -> tuple[np.ndarray, np.ndarray]:
    """Coefficient rows (descending) of G/|k|'s numerator and denominator (without the
    integrators) at the root coordinates ``roots`` (n_sets, n − 1: the vectors without
    the gain), times ``sign`` (a number or one per row): the numpy counterpart of
    :meth:`Parametrization.controller_polys_sx` at unit gain."""
    sl = param.slices()
    roots = np.atleast_2d(np.asarray(roots, float))
    n = roots.shape[0]
    num = np.broadcast_to(np.asarray(sign, float), (n,)).reshape(n, 1).copy()
    den = np.ones((n, 1))
    for name, target in (("rz", "num"), ("rp", "den")):
        for i in range(sl[name].start - 1, sl[name].stop - 1):
            f = np.stack([np.ones(n), 10.0 ** roots[:, i]], axis=1)
            if target == "num":
                num = polymul_rows(num, f)
            else:
                den = polymul_rows(den, f)
    for name, target in (("cz", "num"), ("cp", "den")):
        for i in range(sl[name].start - 1, sl[name].stop - 1, 2):
            wn = 10.0 ** roots[:, i]
            f = np.stack([np.ones(n), 2.0 * roots[:, i + 1] * wn, wn * wn], axis=1)
            if target == "num":
                num = polymul_rows(num, f)
            else:
                den = polymul_rows(den, f)
    return num, den


def polymul_sx(a: list, b: list) -> list:
    """Product of two polynomials given by coefficient lists (descending), numbers or
    casadi expressions."""
    out = [0.0] * (len(a) + len(b) - 1)
    for i, ai in enumerate(a):
        for j, bj in enumerate(b):
            out[i + j] = out[i + j] + ai * bj
    return out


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

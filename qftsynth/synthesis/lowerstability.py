"""Nominal closed-loop stability over a box of controller roots, for the lower bound.

A certified design's nominal closed loop is stable. For the loop L = k·R(s),
R = P0·G/khf (the roots in a box B, the gain k > 0), a closed-loop pole can
reach the imaginary axis only where k·R(jω) = −1: at a gain k = 1/|R(jω)|
where ∠R(jω) = −180° (mod 360°); the leading coefficient of the characteristic
polynomial never vanishes (L strictly proper). Enclosing ∠R and |R| over
frequency cells that cover (0, ∞) and the whole box gives a set of gains,
a union of intervals, outside which no pole crosses the axis for any root set
of the box. On each interval of gains between them (connected, as the box is)
the number of unstable poles is therefore the same for every root set and gain:
one root test at the box's centre decides it, and where it finds an unstable
pole every gain of the interval is forbidden for the whole box.

The cells: log-spaced between ω_B (a hundredth of the smallest nonzero root
magnitude) and ω_T (a hundred times the largest); below ω_B and above ω_T each
factor (jω − r) is within |r|/ω (or ω/|r|) of its asymptote in relative
magnitude and within asin of that in phase, which bounds R there.

Takes: the structure, the nominal plant's (num, den, cancel) (a delay as its
Padé approximant, as the verification takes it), the root box and ζ range.
Returns: forbidden gain intervals [dB of khf] per box.
"""

from __future__ import annotations

import math

import numpy as np

from ..lti.poly import companion
from ..lti.tf import polymul_rows
from ..model.problem import ControllerStructure
from .parametrization import Parametrization, unit_gain_polys
from .rootbox import enclosure, relative_dc, union_keep

__all__ = ["NominalStability"]

_CELLS_PER_DECADE = 12
_GAPS = 6          # gain intervals between crossings tested per box, lowest first
_UNSTABLE = 1e-7   # a root this far right of the axis (relative) is surely unstable
_PAD = 1e-9


def _fixed_factor(w0: np.ndarray, w1: np.ndarray, r: complex, pair: bool):
    """Phase [rad] and magnitude [dB] ranges of (jω − r) (or of (jω − r)(jω − r̄) for a
    pair) over ω ∈ [w0, w1]: monotone in ω (the pair's magnitude least at
    ω² = ωn²(1 − 2ζ²))."""
    with np.errstate(divide="ignore", invalid="ignore"):
        if not pair:
            a = -r.real
            ph = np.arctan2(w0, a), np.arctan2(w1, a)
            mag = 10 * np.log10(w0 * w0 + a * a), 10 * np.log10(w1 * w1 + a * a)
            return np.minimum(*ph), np.maximum(*ph), np.minimum(*mag), np.maximum(*mag)
        wn = abs(r)
        z = -r.real / wn

        def g(w):
            return (wn * wn - w * w) ** 2 + 4 * z * z * wn * wn * w * w

        ph = (np.arctan2(2 * z * wn * w0, wn * wn - w0 * w0),
              np.arctan2(2 * z * wn * w1, wn * wn - w1 * w1))
        vstar = np.clip(wn * wn * max(0.0, 1 - 2 * z * z), w0 * w0, w1 * w1)
        lo = 10 * np.log10((wn * wn - vstar) ** 2 + 4 * z * z * wn * wn * vstar)
        hi = 10 * np.log10(np.maximum(g(w0), g(w1)))
        return np.minimum(*ph), np.maximum(*ph), lo, hi


class NominalStability:
    """The gains at which the nominal closed loop is surely unstable, per box."""

    def __init__(self, structure: ControllerStructure, plant, root_range: tuple[float, float],
                 zeta: tuple[float, float]):
        pn, pd, cancel = plant
        self.structure = structure
        self.pn, self.pd, self.cancel = np.asarray(pn, float), np.asarray(pd, float), cancel
        zeros, poles = np.roots(self.pn), np.roots(self.pd)
        scale = max(1.0, *np.abs(zeros), *np.abs(poles))
        nz0 = int(np.sum(np.abs(zeros) <= 1e-12 * scale))
        np0 = int(np.sum(np.abs(poles) <= 1e-12 * scale))
        zeros = zeros[np.abs(zeros) > 1e-12 * scale]
        poles = poles[np.abs(poles) > 1e-12 * scale]
        self.m = np0 - nz0 + structure.integrators  # integrators of the loop (net)
        self.rel = (self.pd.size - 1 + structure.n_poles) - (self.pn.size - 1 + structure.n_zeros)
        zh = zeta[1]
        spread = zh + math.sqrt(zh * zh - 1) if zh > 1 else 1.0  # an overdamped pair's roots
        mags = np.abs(np.concatenate([zeros, poles]))
        self.w_b = min([root_range[0] / spread, *mags]) / 100.0
        self.w_t = max([root_range[1] * spread, *mags]) * 100.0
        self.r_lo, self.r_hi = root_range[0] / spread, root_range[1] * spread
        n = max(8, int(math.ceil(_CELLS_PER_DECADE * math.log10(self.w_t / self.w_b))))
        edges = np.logspace(math.log10(self.w_b), math.log10(self.w_t), n + 1)
        # finer cells towards each lightly damped plant root's magnitude (ζ < 0.2):
        # it makes |R| vary fast there (unbounded for a root on the axis), and a
        # wide cell's magnitude range would hold every gain
        roots = np.concatenate([zeros, poles])
        light = mags[np.abs(roots.real) < 0.2 * mags]   # ζ < 0.2, the axis included
        steps = 2.0 ** -np.arange(1, 31, 2)
        near = light[:, None] * (1.0 + np.concatenate([-steps, steps])[None, :])
        near = near[(near > self.w_b) & (near < self.w_t)]
        edges = np.unique(np.concatenate([edges, near]))
        n = edges.size - 1
        self.w0, self.w1 = edges[:-1], edges[1:]
        lead = self.pn[0] / self.pd[0]
        self.lead = lead
        # the plant's part of R over the cells
        ph_l = np.full(n, math.pi if lead < 0 else 0.0)
        ph_h = ph_l.copy()
        mag_l = np.full(n, 20 * math.log10(abs(lead)))
        mag_h = mag_l.copy()
        for roots, sgn in ((zeros, 1.0), (poles, -1.0)):
            for r in roots:
                if r.imag < -1e-12 * abs(r):
                    continue  # the pair is taken with its upper member
                pl, ph, ml, mh = _fixed_factor(self.w0, self.w1, complex(r),
                                               abs(r.imag) > 1e-12 * abs(r))
                if sgn > 0:
                    ph_l, ph_h, mag_l, mag_h = ph_l + pl, ph_h + ph, mag_l + ml, mag_h + mh
                else:
                    ph_l, ph_h, mag_l, mag_h = ph_l - ph, ph_h - pl, mag_l - mh, mag_h - ml
        k = np0 - nz0
        self.plant_cells = (ph_l - k * math.pi / 2, ph_h - k * math.pi / 2,
                            mag_l - 20 * k * np.log10(self.w1), mag_h - 20 * k * np.log10(self.w0))
        # the ends: R ≈ R0·(jω)^−m below ω_B, R∞·(jω)^−rel above ω_T
        low_n = self.pn[np.flatnonzero(self.pn)[-1]]
        low_d = self.pd[np.flatnonzero(self.pd)[-1]]
        self.plant_dc = (low_n / low_d, zeros, poles)

    def _ends(self, sign: np.ndarray, lo: np.ndarray, hi: np.ndarray, ref: float | None = None):
        """Crossing gain intervals [dB] of the two end cells (B, 2, 2), NaN: none; with
        ``ref`` gains λ of the loop at ω_r (:meth:`gaps`)."""
        b = lo.shape[0]
        out = np.full((b, 2, 2), np.nan)
        r0, zeros, poles = self.plant_dc
        mz = np.abs(zeros)
        mp = np.abs(poles)
        n_c = self.structure.n_zeros + self.structure.n_poles - self.structure.integrators
        # bottom: every nonzero root |r| >= min(plant roots, r_lo) > 100·ω_B
        sig_z = self.w_b / mz
        sig_p = self.w_b / mp
        sig_c = self.w_b / self.r_lo
        dev = np.sum(np.arcsin(sig_z)) + np.sum(np.arcsin(sig_p)) + n_c * math.asin(sig_c)
        ratio_lo = 20 * (np.sum(np.log10(1 - sig_z)) - np.sum(np.log10(1 + sig_p))) + \
            20 * n_c * math.log10(1 - sig_c)
        ratio_hi = 20 * (np.sum(np.log10(1 + sig_z)) - np.sum(np.log10(1 - sig_p))) + \
            20 * n_c * math.log10(1 + sig_c)
        # |R0| over the box: the controller's DC magnitude ∏a/∏b (its ω→0 factor
        # magnitudes at ω = 0), the plant's |R0| times its nonzero roots' ∏|z|/∏|p|
        if ref is None:
            c_lo, c_hi = _dc_magnitude(self.structure, lo, hi)
        else:  # the DC factor relative to |G(jω_r)|/khf, and |G(jω_r)|/khf itself
            c_lo, c_hi = relative_dc(self.structure, lo, hi, ref)
            _, _, r_lo, r_hi = enclosure(self.structure, np.array([float(ref)]), lo, hi)
            r_lo, r_hi = r_lo[:, 0], r_hi[:, 0]
        p0 = 20 * math.log10(abs(r0))
        ph0 = (math.pi if r0 < 0 else 0.0) + np.where(sign < 0, math.pi, 0.0) - \
            self.m * math.pi / 2
        base_lo = p0 + c_lo + ratio_lo - 20 * self.m * math.log10(self.w_b)
        base_hi = p0 + c_hi + ratio_hi - 20 * self.m * math.log10(self.w_b)
        cross = _holds_minus_pi(ph0 - dev - _PAD, ph0 + dev + _PAD)
        if self.m > 0:    # |R| >= base_lo: crossings at k <= 1/base_lo
            iv = (np.full(b, -np.inf), -base_lo)
        elif self.m < 0:  # |R| <= base_hi
            iv = (-base_hi, np.full(b, np.inf))
        else:
            iv = (-base_hi, -base_lo)
        out[cross, 0, 0], out[cross, 0, 1] = iv[0][cross] - _PAD, iv[1][cross] + _PAD
        # top: every root |r| <= max(plant roots, r_hi) < ω_T/100
        rho_z, rho_p, rho_c = mz / self.w_t, mp / self.w_t, self.r_hi / self.w_t
        n_cz = self.structure.n_zeros
        n_cp = self.structure.n_poles - self.structure.integrators
        dev = np.sum(np.arcsin(rho_z)) + np.sum(np.arcsin(rho_p)) + \
            (n_cz + n_cp) * math.asin(rho_c)
        top = 20 * (math.log10(abs(self.lead)) + np.sum(np.log10(1 + rho_z)) -
                    np.sum(np.log10(1 - rho_p)) + n_cz * math.log10(1 + rho_c) -
                    n_cp * math.log10(1 - rho_c) - self.rel * math.log10(self.w_t))
        ph_inf = (math.pi if self.lead < 0 else 0.0) + np.where(sign < 0, math.pi, 0.0) - \
            self.rel * math.pi / 2
        cross = _holds_minus_pi(ph_inf - dev - _PAD, ph_inf + dev + _PAD)
        start = np.full(b, -top) if ref is None else r_lo - top  # λ = k + |G(jω_r)|/khf
        out[cross, 1, 0], out[cross, 1, 1] = start[cross] - _PAD, np.inf
        return out

    def forbidden(self, sign: np.ndarray, lo: np.ndarray, hi: np.ndarray,
                  hint: np.ndarray | None = None) -> np.ndarray:
        """Gain intervals [dB of khf] where every root set of each box (rows of lo, hi
        with its sign) has an unstable nominal closed loop: (B, _GAPS, 2), NaN-padded.

        hint : (B,) [dB], optional: a gap holding it is tested there (any gain of a
        gap decides it; at the gain the bound would take, the unstable poles are as
        far right as they will matter, where at a gap's far end they can sit within
        rounding of the axis, e.g. a double integrator's at a low gain)."""
        return self.gaps(sign, lo, hi, hint)[0]

    def gaps(self, sign: np.ndarray, lo: np.ndarray, hi: np.ndarray,
             hint: np.ndarray | None = None, ref: float | None = None
             ) -> tuple[np.ndarray, np.ndarray]:
        """(unstable, stable): the gaps of gains [dB] between crossing intervals that
        the root test found unstable, and those where it found no pole clearly right
        of the axis, each (B, _GAPS, 2),
        NaN-padded (:meth:`forbidden`). Both hold for every root set of the box and so
        of any box inside it: a sub-box's crossing gains are among the box's, so each
        of the box's gaps lies inside one gap of the sub-box, over which the number of
        unstable poles is the one the box's test found (the lower bound reuses the
        unstable gaps as proved and the others only to skip a test, never as proof)."""
        b = lo.shape[0]
        out = np.full((b, _GAPS, 2), np.nan)
        if self.rel < 1:
            return out, out.copy()
        # with ref, magnitudes relative to ω_r: the gains are λ, not khf
        c_pl, c_ph, c_ml, c_mh = enclosure(self.structure, self.w0, lo, hi, self.w1, ref)
        pl, ph, ml, mh = self.plant_cells
        s = np.where(sign < 0, math.pi, 0.0)[:, None]
        ph_lo, ph_hi = c_pl + pl[None, :] + s, c_ph + ph[None, :] + s
        m_lo, m_hi = c_ml + ml[None, :], c_mh + mh[None, :]
        cross = _holds_minus_pi(ph_lo, ph_hi)
        k_lo = np.where(cross, -m_hi - _PAD, np.nan)
        k_hi = np.where(cross, -m_lo + _PAD, np.nan)
        ends = self._ends(sign, lo, hi, ref)
        k_lo = np.concatenate([k_lo, ends[..., 0]], axis=1)
        k_hi = np.concatenate([k_hi, ends[..., 1]], axis=1)
        k_lo = np.where(np.isnan(k_lo) | np.isnan(k_hi), np.nan, k_lo)
        pieces = union_keep(k_lo, k_hi, k_lo.shape[1])  # every crossing interval
        # the gaps between them, lowest first
        a = np.concatenate([np.full((b, 1), -np.inf), pieces[..., 1]], axis=1)
        z = np.concatenate([pieces[..., 0], np.full((b, 1), np.inf)], axis=1)
        n_p = np.sum(~np.isnan(pieces[..., 0]), axis=1)
        idx = np.arange(a.shape[1])[None, :]
        z = np.where(idx == n_p[:, None], np.inf, z)
        ok = (idx <= n_p[:, None]) & (z > a)
        a, z, ok = a[:, :_GAPS], z[:, :_GAPS], ok[:, :_GAPS]
        test = np.where(np.isinf(a) & np.isinf(z), 0.0,
                        np.where(np.isinf(a), z - 20.0, np.where(np.isinf(z), a + 20.0,
                                                                 0.5 * (a + z))))
        if hint is not None:
            h = np.asarray(hint, float)[:, None] + 1e-6
            test = np.where((a < h) & (h < z) & np.isfinite(h), h, test)
        unstable = np.zeros(ok.shape, dtype=bool)
        rows, cols = np.nonzero(ok)
        if rows.size:
            mid = 0.5 * (lo + hi)
            k_db = test[rows, cols]
            if ref is not None:  # khf = λ − |G(jω_r)|/khf at the centre
                _, _, m_r, _ = enclosure(self.structure, np.array([float(ref)]), mid[rows],
                                         mid[rows])
                k_db = k_db - m_r[:, 0]
            unstable[rows, cols] = self._unstable(sign[rows], mid[rows], k_db)
        out[..., 0] = np.where(unstable, a, np.nan)
        out[..., 1] = np.where(unstable, z, np.nan)
        stable = np.full_like(out, np.nan)
        fine = ok & ~unstable
        stable[..., 0] = np.where(fine, a, np.nan)
        stable[..., 1] = np.where(fine, z, np.nan)
        return out, stable

    def _unstable(self, sign: np.ndarray, x: np.ndarray, k_db: np.ndarray) -> np.ndarray:
        """The nominal closed loop at roots x (rows), sign and gain k [dB] has a pole
        clearly right of the imaginary axis."""
        num, den = unit_gain_polys(Parametrization(self.structure, 1), x, sign)
        nl = polymul_rows(self.pn[None, :], num) * (10.0 ** (k_db / 20.0))[:, None]
        dl = polymul_rows(self.pd[None, :], den)
        if self.structure.integrators:
            dl = np.pad(dl, ((0, 0), (0, self.structure.integrators)))
        width = max(nl.shape[1], dl.shape[1])
        nl = np.pad(nl, ((0, 0), (width - nl.shape[1], 0)))
        dl = np.pad(dl, ((0, 0), (width - dl.shape[1], 0)))
        if self.cancel:
            nl, dl = nl[:, :-self.cancel], dl[:, :-self.cancel]
        char = dl + nl
        first = np.argmax(np.abs(char) > 0, axis=1)
        out = np.zeros(char.shape[0], dtype=bool)
        for lead in np.unique(first):
            rows = np.flatnonzero(first == lead)
            c = char[rows, lead:]
            if c.shape[1] <= 1 or not np.all(np.isfinite(c)):
                continue
            vals = np.linalg.eigvals(companion(c))
            out[rows] = np.any(vals.real > _UNSTABLE * np.maximum(1.0, np.abs(vals)), axis=1)
        return out


def _dc_magnitude(structure: ControllerStructure, lo: np.ndarray, hi: np.ndarray):
    """Range [dB] of G/khf's DC factor ∏a·∏ωn² / ∏b·∏ωn² over boxes (B,) each."""
    sl = Parametrization(structure, 1).slices()
    c_lo = np.zeros(lo.shape[0])
    c_hi = np.zeros(lo.shape[0])
    for name, sgn, step, per in (("rz", 1, 1, 20.0), ("rp", -1, 1, 20.0), ("cz", 1, 2, 40.0),
                                 ("cp", -1, 2, 40.0)):
        for i in range(sl[name].start - 1, sl[name].stop - 1, step):
            if sgn > 0:
                c_lo, c_hi = c_lo + per * lo[:, i], c_hi + per * hi[:, i]
            else:
                c_lo, c_hi = c_lo - per * hi[:, i], c_hi - per * lo[:, i]
    return c_lo, c_hi


def _holds_minus_pi(lo: np.ndarray, hi: np.ndarray) -> np.ndarray:
    """[lo, hi] [rad] holds −π + 2πn for some integer n."""
    with np.errstate(invalid="ignore"):
        return np.floor((hi + math.pi) / (2 * math.pi)) >= np.ceil((lo + math.pi) / (2 * math.pi))

"""Reproduce the flywheel-inverted-pendulum paper's hand design, claim by claim.

The paper (shared/paper/flywheel-pendulum-qft-paper.txt) designs a QFT
controller G, a prefilter F and a PID for a flywheel inverted pendulum. This
script runs the paper's own numbers through qftsynth's machinery (spec
loader, plant families, templates, bounds, dense verification, batched
closed-loop poles and step responses) and prints, claim by claim, what the
paper says, what we measure and whether the claim holds. Every number printed
is computed in the run; the figures given in DESIGN.md are printed beside ours
with a statement of agreement. It also writes figures mirroring the paper's
Figs. 5-10 and the table as markdown to ``--out``.

Usage::

    python benchmarks/reproduce_paper.py [--out ./qftsynth-out/paper/]

Plant sets: "printed" is the paper's printed nominal plant
1570 s / (s^3 + 278 s^2 - 135 s - 1.66e5) (examples/fip_printed.toml);
"physical" is the paper's formula with its printed parameter values
(examples/fip_paper.toml), Kb, Kt, Ra, JC2, m2 each in [nominal, 2 x nominal];
"family" is qftsynth's dense verification set of that box.
"""

from __future__ import annotations

import argparse
import math
import shlex
import sys
import textwrap
import time
from dataclasses import dataclass
from decimal import Decimal
from pathlib import Path

import numpy as np

import qftsynth
from qftsynth import ZPK, Design
from qftsynth.analysis.check import verification_samples
from qftsynth.lti.poly import batched_roots, trailing_zeros
from qftsynth.lti.steps import step_batch
from qftsynth.lti.tf import polymul_rows

ROOT = Path(__file__).resolve().parents[1]
SPEC_PHYSICAL = ROOT / "examples" / "fip_paper.toml"
SPEC_PRINTED = ROOT / "examples" / "fip_printed.toml"

# Figures stated in DESIGN.md ("The paper ... and what a faithful reproduction
# finds"), kept as the text printed there so that the number of digits is known.
DESIGN_MD = {
    "derived_num": "45.28",
    "derived_den": ("1", "194.7", "-224.5", "-4.723e4"),
    "derived_poles": ("-194.6", "15.53", "-15.63"),
    "printed_poles": ("-276.3", "23.68", "-25.37"),
    "qft_printed_cl_pole": ("1.03e4", "2.04e4"),  # re, im of the unstable pair
    "min_max_t": "9.5",  # "about 9.5"
    "pid_cl_poles": ("-15647", "-177.5", "-90.4"),
    "pid_max_t": "1.004",
    "pid_overshoot_pct": "0.24",
}

# The paper's time-domain targets (section III).
OVERSHOOT_TARGET_PCT = 20.0
SETTLING_TARGET_S = 0.040


# ---------------------------------------------------------------------------
# small helpers
# ---------------------------------------------------------------------------

@dataclass
class Row:
    key: str
    claim: str
    measured: str
    verdict: str


def agrees(ours: float, ref: str) -> bool:
    """True when ``ours`` matches the printed ``ref`` to one unit in its last digit."""
    d = Decimal(ref)
    ulp = float(Decimal(1).scaleb(d.as_tuple().exponent))
    return abs(float(ours) - float(d)) <= ulp * (1 + 1e-9)


def agree_word(ok: bool) -> str:
    return "agree" if ok else "DISAGREE"


def match_roots(ours: np.ndarray, refs: tuple[str, ...]) -> tuple[list[complex], bool]:
    """For each printed reference root, our nearest root, and whether all agree."""
    picked, ok = [], True
    for ref in refs:
        r = float(ref)
        k = int(np.argmin(np.abs(ours - r)))
        picked.append(complex(ours[k]))
        ok &= agrees(ours[k].real, ref) and abs(ours[k].imag) < 1e-6 * max(1.0, abs(r))
    return picked, ok


def fmt_poly(coeffs: np.ndarray, var: str = "s") -> str:
    """Descending-power coefficients as text, e.g. ``s^3 + 194.7 s^2 - 224.5 s - 4.723e+04``."""
    coeffs = np.asarray(coeffs, dtype=float)
    deg = coeffs.size - 1
    parts = []
    for i, c in enumerate(coeffs):
        p = deg - i
        if c == 0:
            continue
        mono = "" if p == 0 else (var if p == 1 else f"{var}^{p}")
        mag = abs(c)
        num = "" if (mag == 1 and p > 0) else f"{mag:.4g}"
        term = f"{num} {mono}".strip()
        parts.append(("- " if c < 0 else "+ ") + term)
    text = " ".join(parts)
    return text[2:] if text.startswith("+ ") else "-" + text[2:]


def fmt_roots(roots: np.ndarray) -> str:
    out = []
    for r in sorted(np.asarray(roots, dtype=complex), key=lambda z: (z.real, -z.imag)):
        if abs(r.imag) < 1e-9 * max(1.0, abs(r)):
            out.append(f"{r.real:+.4g}")
        elif r.imag > 0:
            out.append(f"{r.real:+.4g} ± {r.imag:.4g}j")
    return ", ".join(out)


def fmt_t(t: float) -> str:
    if not math.isfinite(t):
        return "not settled in the window"
    return f"{t * 1e3:.3g} ms"


def strip_to_degree(rows: np.ndarray) -> list[np.ndarray]:
    out = []
    for r in np.atleast_2d(rows):
        nz = np.flatnonzero(r != 0)
        out.append(r[nz[0]:] if nz.size else r[-1:])
    return out


def loop_polynomials(num_p: np.ndarray, den_p: np.ndarray, g: ZPK
                     ) -> tuple[np.ndarray, np.ndarray]:
    """L = P·G as (num, den) rows (n, d+1) with the common power of s cancelled.

    The plant's zero at s = 0 cancels one of G's integrators exactly; the
    closed-loop poles are the roots of den + num afterwards.
    """
    gnum, gden = g.num_den()
    num_l = polymul_rows(num_p, gnum)
    den_l = polymul_rows(den_p, gden)
    width = max(num_l.shape[1], den_l.shape[1])
    num_l = np.pad(num_l, ((0, 0), (width - num_l.shape[1], 0)))
    den_l = np.pad(den_l, ((0, 0), (width - den_l.shape[1], 0)))
    common = np.minimum(trailing_zeros(num_l), trailing_zeros(den_l))
    out_n = np.zeros_like(num_l)
    out_d = np.zeros_like(den_l)
    for k in np.unique(common):
        rows = np.flatnonzero(common == k)
        k = int(k)
        if k == 0:
            out_n[rows], out_d[rows] = num_l[rows], den_l[rows]
        else:
            out_n[rows, k:] = num_l[rows, :-k]
            out_d[rows, k:] = den_l[rows, :-k]
    return out_n, out_d


def closed_loop_poles(num_p: np.ndarray, den_p: np.ndarray, g: ZPK) -> list[np.ndarray]:
    num_l, den_l = loop_polynomials(num_p, den_p, g)
    return batched_roots(den_l + num_l)


def output_steps(num_p, den_p, g: ZPK, f: ZPK, t_end: float, n_t: int = 2000, keep: int = 0):
    """Unit-step responses of y/r = F·L/(1+L), batched (qftsynth.lti.steps.step_batch)."""
    num_l, den_l = loop_polynomials(num_p, den_p, g)
    fnum, fden = f.num_den()
    return step_batch(polymul_rows(num_l, fnum), polymul_rows(den_l + num_l, fden), t_end, n_t,
                      keep=keep)


def effort_transfer(num_p, den_p, g: ZPK, f: ZPK) -> tuple[np.ndarray, np.ndarray]:
    """u/r = F·G/(1+PG) = F·Gn·Pd / (Fd·(Gd·Pd + Gn·Pn)), NOT cancelled at s = 0:
    a plant zero at s = 0 becomes a pole of u/r there (a ramping effort)."""
    gnum, gden = g.num_den()
    fnum, fden = f.num_den()
    num = polymul_rows(polymul_rows(den_p, gnum), fnum)
    a = polymul_rows(den_p, gden)
    b = polymul_rows(num_p, gnum)
    width = max(a.shape[1], b.shape[1])
    char = np.pad(a, ((0, 0), (width - a.shape[1], 0))) + \
        np.pad(b, ((0, 0), (width - b.shape[1], 0)))
    den = polymul_rows(char, fden)
    width = max(num.shape[1], den.shape[1])
    num = np.pad(num, ((0, 0), (width - num.shape[1], 0)))
    den = np.pad(den, ((0, 0), (width - den.shape[1], 0)))
    return num, den


def split_impulsive(num: np.ndarray, den: np.ndarray
                    ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Split improper rows num/den = q1·s + proper part (degree excess at most 1).

    Returns (impulse area q1 per row, proper numerator rows, den rows), so that the
    step response is q1·δ(t) plus the step response of the proper part.
    """
    dens = strip_to_degree(den)
    nums = strip_to_degree(num)
    impulse = np.zeros(num.shape[0])
    width = max(d.size for d in dens)
    out_n = np.zeros((num.shape[0], width))
    out_d = np.zeros((num.shape[0], width))
    for i, (n_i, d_i) in enumerate(zip(nums, dens, strict=True)):
        excess = n_i.size - d_i.size
        if excess > 1:
            raise ValueError("effort transfer improper by more than one degree")
        if excess == 1:
            impulse[i] = n_i[0] / d_i[0]
            n_i = np.polysub(n_i, impulse[i] * np.polymul([1.0, 0.0], d_i))[-d_i.size:]
        out_n[i, width - n_i.size:] = n_i
        out_d[i, width - d_i.size:] = d_i
    return impulse, out_n, out_d


def unstable_count(roots: list[np.ndarray]) -> int:
    return int(sum(np.any(r.real >= 0) for r in roots))


def t_max(report) -> float:
    return float(np.nanmax(report.envelopes["stability"]["max"]))


def tracking_side(report) -> str:
    c = report.check("tracking")
    j = int(np.argmin(np.abs(report.omega - c.at_frequency)))
    env = report.envelopes["tracking"]
    above = 20 * np.log10(env["max"][j] / env["bound"][j])
    return "above the upper bound" if above >= c.worst_excess_db - 1e-9 else \
        "below the lower bound"


def wrap_table(rows: list[Row], widths=(5, 34, 64, 15)) -> str:
    header = Row("#", "claim (paper)", "measured (qftsynth, this run)", "verdict")
    sep = "  "
    lines = []

    def emit(r: Row) -> None:
        cols = [textwrap.wrap(x, w) or [""] for x, w in
                zip((r.key, r.claim, r.measured, r.verdict), widths, strict=True)]
        for k in range(max(len(c) for c in cols)):
            lines.append(sep.join((c[k] if k < len(c) else "").ljust(w)
                                  for c, w in zip(cols, widths, strict=True)).rstrip())

    emit(header)
    lines.append(sep.join("-" * w for w in widths))
    for r in rows:
        emit(r)
        lines.append("")
    return "\n".join(lines)


def markdown_table(rows: list[Row]) -> str:
    def esc(x: str) -> str:
        return x.replace("|", "\\|")
    out = ["| # | claim (paper) | measured (qftsynth, this run) | verdict |",
           "|---|---|---|---|"]
    out += [f"| {r.key} | {esc(r.claim)} | {esc(r.measured)} | {esc(r.verdict)} |"
            for r in rows]
    return "\n".join(out)


# ---------------------------------------------------------------------------
# the reproduction
# ---------------------------------------------------------------------------

def paper_formula(p: dict[str, float]) -> tuple[list[float], list[float]]:
    """The paper's P(s) evaluated in plain Python (an oracle for the spec file's expressions)."""
    rho = p["Kb"] * p["Kt"] / p["Ra"] + p["b2"]
    nu = p["Kt"] / p["Ra"]
    phi = 1.0 / (p["J1"] + p["m2"] * p["l1"] ** 2)
    gamma = (p["m1"] * p["lC1"] + p["m2"] * p["l1"]) * p["g"]
    zeta = 1.0 / p["JC2"] + phi
    num = [nu * phi, 0.0]
    den = [1.0, p["b1"] * phi + rho * zeta, phi * (p["b1"] * rho / p["JC2"] - gamma),
           -gamma * phi * rho / p["JC2"]]
    return num, den


def run() -> tuple[list[Row], dict]:
    t_start = time.perf_counter()
    phys = qftsynth.load_spec(SPEC_PHYSICAL)
    prin = qftsynth.load_spec(SPEC_PRINTED)
    h_qft = phys.hand_design("paper_qft")
    h_pid = phys.hand_design("paper_pid")
    g_qft, f_qft, g_pid = h_qft.controller, h_qft.prefilter, h_pid.controller
    one = ZPK.constant(1.0)
    d_qft = Design(g_qft, f_qft, problem=phys.name, name="paper_qft")
    d_pid = Design(g_pid, None, problem=phys.name, name="paper_pid")

    nominal = phys.plant.nominal_values()
    pn_phys, pd_phys = phys.plant.polynomials(nominal[None, :])
    pn_prin, pd_prin = prin.plant.polynomials(prin.plant.nominal_values()[None, :])
    values, nominal_index, sampling = verification_samples(phys)
    pn_fam, pd_fam = phys.plant.polynomials(values)

    # dense verification: printed plant, physical nominal, physical family
    reports = {}
    for d in (d_qft, d_pid):
        reports[d.name, "printed"] = qftsynth.verify(prin, d)
        reports[d.name, "nominal"] = qftsynth.verify(phys, d, values=nominal[None, :])
        reports[d.name, "family"] = qftsynth.verify(phys, d)
    rows: list[Row] = []
    info: dict = {"sampling": sampling, "omega": reports["paper_qft", "family"].omega}

    # -- 1. the plant ---------------------------------------------------------
    params = {p.name: float(p.nominal) for p in phys.plant.parameters}
    hand_num, hand_den = paper_formula(params)
    rel_dev = max(abs(a - b) / max(abs(b), 1e-300) for a, b in
                  zip([*pn_phys[0], *pd_phys[0]], [*hand_num, *hand_den], strict=True)
                  if b != 0)
    ok_num = agrees(pn_phys[0, 0], DESIGN_MD["derived_num"])
    ok_den = all(agrees(a, r) for a, r in zip(pd_phys[0], DESIGN_MD["derived_den"], strict=True))
    ratio_num = pn_prin[0, 0] / pn_phys[0, 0]
    ratios_den = pd_prin[0, 1:] / pd_phys[0, 1:]
    coeff_same = np.allclose(pn_prin[0], pn_phys[0], rtol=5e-3) and \
        np.allclose(pd_prin[0], pd_phys[0], rtol=5e-3)
    gain_max = float(pn_fam[:, 0].max())
    in_box = pn_fam[:, 0].min() <= pn_prin[0, 0] <= gain_max
    rows.append(Row(
        "1a", "P(s) = νφs/(s³ + (b1φ+ρζ)s² + φ(b1ρ/JC2−γ)s − γφρ/JC2) "
        "= 1570s/(s³ + 278s² − 135s − 1.66e5), with the printed parameter values",
        f"printed: {pn_prin[0, 0]:.4g} s / ({fmt_poly(pd_prin[0])}); the formula with the "
        f"printed parameters (qftsynth, fip_paper.toml nominal): {pn_phys[0, 0]:.4g} s / "
        f"({fmt_poly(pd_phys[0])}) [plain-Python evaluation of the formula: max relative "
        f"difference {rel_dev:.1e}]. Printed/derived: numerator ×{ratio_num:.3g}, s², s¹, s⁰ "
        f"coefficients ×{ratios_den[0]:.3g}, ×{ratios_den[1]:.3g}, ×{ratios_den[2]:.3g}. "
        f"DESIGN.md (45.28 s/(s³ + 194.7s² − 224.5s − 4.723e4)): "
        f"{agree_word(ok_num and ok_den)}. No plant of the uncertainty box reaches the printed "
        f"gain: νφ ≤ {gain_max:.4g} over the verification set",
        "holds" if coeff_same else "does not hold (printed P does not follow from the "
        "printed parameters" + ("" if in_box else "; not even a member of the family") + ")"))

    roots_phys = batched_roots(pd_phys)[0]
    roots_prin = batched_roots(pd_prin)[0]
    _, ok_rp = match_roots(roots_phys, DESIGN_MD["derived_poles"])
    _, ok_rq = match_roots(roots_prin, DESIGN_MD["printed_poles"])
    n_rhp_phys = int(np.sum(roots_phys.real > 0))
    n_rhp_prin = int(np.sum(roots_prin.real > 0))
    n_rhp_fam = np.array([np.sum(r.real > 0) for r in batched_roots(pd_fam)])
    third = pd_prin.shape[1] - 1 == 3 and pd_phys.shape[1] - 1 == 3
    rows.append(Row(
        "1b", "\"This is a third-order system with one unstable pole.\"",
        f"printed P poles {fmt_roots(roots_prin)} (DESIGN.md −276.3, +23.68, −25.37: "
        f"{agree_word(ok_rq)}); derived P poles {fmt_roots(roots_phys)} (DESIGN.md −194.6, "
        f"+15.53, −15.63: {agree_word(ok_rp)}); both third order, {n_rhp_prin} and "
        f"{n_rhp_phys} RHP pole(s); family: {int(np.sum(n_rhp_fam == 1))} of {n_rhp_fam.size} "
        "plants have exactly one RHP pole; plus a zero at s = 0 in all",
        "holds (for both)" if third and n_rhp_prin == 1 and n_rhp_phys == 1
        and np.all(n_rhp_fam == 1) else "does not hold"))

    # -- 2. closed-loop stability ---------------------------------------------
    cl_prin = closed_loop_poles(pn_prin, pd_prin, g_qft)[0]
    cl_phys = closed_loop_poles(pn_phys, pd_phys, g_qft)[0]
    pair = cl_prin[np.argmax(cl_prin.real)]
    ok_pair = agrees(pair.real, DESIGN_MD["qft_printed_cl_pole"][0]) and \
        agrees(abs(pair.imag), DESIGN_MD["qft_printed_cl_pole"][1])
    rep_f = reports["paper_qft", "family"]
    cross = abs(float(np.max(cl_phys.real)) - float(reports["paper_qft", "nominal"]
                                                    .max_pole_real[0]))
    rows.append(Row(
        "2a", "G = 8440e6(s+164.2)(s+29.08)(s+0.01498)/(s²(s+3.521)(s+4663)) is the robust "
        "controller (implies: stabilizes the nominal plant and the family)",
        f"printed P: closed-loop poles {fmt_roots(cl_prin)} — {int(np.sum(cl_prin.real >= 0))} "
        f"in the RHP (DESIGN.md 1.03e4 ± 2.04e4j: {agree_word(ok_pair)}); physical nominal: "
        f"{fmt_roots(cl_phys)} — max Re {np.max(cl_phys.real):.4g} (verify agrees to "
        f"{cross:.1e}); family: {rep_f.n_unstable} of {rep_f.n_plants} closed loops unstable "
        f"(max Re pole from {rep_f.max_pole_real.min():.4g} to {rep_f.max_pole_real.max():.4g})",
        "does not hold" if unstable_count([cl_prin]) or rep_f.n_unstable else "holds"))

    # the other sign convention (the rig author's script has θ1 of opposite sign)
    cl_neg_prin = closed_loop_poles(-pn_prin, pd_prin, g_qft)[0]
    cl_neg_fam = closed_loop_poles(-pn_fam, pd_fam, g_qft)
    rows.append(Row(
        "2b", "(sign convention) would the printed G work if the plant's sign were flipped "
        "(θ1 of opposite sign, as in the rig author's script)?",
        f"−P printed: closed-loop poles {fmt_roots(cl_neg_prin)}; −P family: "
        f"{unstable_count(cl_neg_fam)} of {len(cl_neg_fam)} unstable",
        "no: unstable either way" if unstable_count([cl_neg_prin]) and
        unstable_count(cl_neg_fam) == len(cl_neg_fam) else "ambiguous (sign matters)"))

    cl_pid = closed_loop_poles(pn_prin, pd_prin, g_pid)[0]
    _, ok_pid_poles = match_roots(cl_pid, DESIGN_MD["pid_cl_poles"])
    cl_pid_phys = closed_loop_poles(pn_phys, pd_phys, g_pid)[0]
    rep_pf = reports["paper_pid", "family"]
    rows.append(Row(
        "2c", "G_PID = (9.960s² + 2680s + 160000)/s (used as a stabilizing comparison)",
        f"printed P: closed-loop poles {fmt_roots(cl_pid)} (DESIGN.md −15647, −177.5, −90.4: "
        f"{agree_word(ok_pid_poles)}); physical nominal: {fmt_roots(cl_pid_phys)}; family: "
        f"{rep_pf.n_unstable} of {rep_pf.n_plants} unstable (max Re pole up to "
        f"{rep_pf.max_pole_real.max():.4g})",
        "holds" if unstable_count([cl_pid]) == 0 and rep_pf.n_unstable == 0
        else "does not hold"))

    # -- 3. frequency domain --------------------------------------------------
    def freq_text(name: str) -> str:
        parts = []
        for where, label in (("printed", "printed P"), ("nominal", "physical nominal"),
                             ("family", f"family ({reports[name, 'family'].n_plants} plants)")):
            r = reports[name, where]
            st = r.check("stability")
            tr = r.check("tracking")
            parts.append(
                f"{label}: max|T| = {t_max(r):.4g} (|T| ≤ 1.2 excess {st.worst_excess_db:+.2f} dB "
                f"at ω = {st.at_frequency:.4g}), tracking excess {tr.worst_excess_db:+.2f} dB at "
                f"ω = {tr.at_frequency:.4g} rad/s ({tracking_side(r)}), "
                f"{r.n_unstable} of {r.n_plants} closed loops unstable")
        return "; ".join(parts)

    rq = [reports["paper_qft", w] for w in ("printed", "nominal", "family")]
    qft_ok = all(r.certified for r in rq)
    rows.append(Row(
        "3a", "With F = 6.659(s+5330)/((s+371.5)(s+97)): \"closed loop system exactly lies "
        "between the robust tracking bounds for all considered uncertainty\" (Fig. 8b), "
        "|T| < 1.2",
        freq_text("paper_qft") + ". Spread max|T|/min|T| vs allowed (F-independent): "
        f"{rq[2].spread.worst_db:+.2f} dB at ω = {rq[2].spread.at_frequency:.4g}",
        "holds" if qft_ok else "does not hold (" + "; ".join(
            [f"tracking band left on the {w}" for w, r in zip(("printed P", "physical nominal",
                                                                "family"), rq, strict=True)
             if not r.check("tracking").passed][:1]
            + ([f"{rq[2].n_unstable} of {rq[2].n_plants} family closed loops unstable, so |T| "
                "describes no response"] if rq[2].n_unstable else [])) + ")"))

    rp = [reports["paper_pid", w] for w in ("printed", "nominal", "family")]
    ok_pid_t = agrees(t_max(rp[0]), DESIGN_MD["pid_max_t"])
    rows.append(Row(
        "3b", "PID, no prefilter (F = 1): the paper makes no frequency-domain claim; measured "
        "against the same specs",
        freq_text("paper_pid") + f". DESIGN.md max|T| = 1.004 on printed P: "
        f"{agree_word(ok_pid_t)}",
        ("|T| ≤ 1.2 holds on the printed P" if rp[0].check("stability").passed else
         "|T| ≤ 1.2 fails on the printed P") + "; " +
        ("holds on the family" if rp[2].check("stability").passed else
         "does not hold on the family") + "; tracking fails (no prefilter)"))

    # the Fig. 7 claim: every design-frequency point of L0 on the allowed side
    tpl = qftsynth.templates(phys)
    bnd = qftsynth.bounds(phys, tpl)
    p0_design = tpl.nominal
    l0 = p0_design * g_qft.freqresp(tpl.omega)
    margins = np.array([float(bnd.margin_db(w, 20 * np.log10(abs(v)), np.angle(v, deg=True)))
                        for w, v in zip(tpl.omega, l0, strict=True)])
    viol = [f"ω = {w:g}: {m:+.1f} dB" for w, m in zip(tpl.omega, margins, strict=True) if m < 0]
    rows.append(Row(
        "3c", "\"each circle needs to be above its associated tracking bound and outside of the "
        "closed contours of the stability bounds\" — achieved in Fig. 7",
        f"qftsynth bounds ({tpl.sampling}, {tpl.n_plants} plants, 1° phase grid) against "
        f"L0 = P0·G with the physical nominal P0: margins at ω = "
        + ", ".join(f"{w:g}" for w in tpl.omega) + " rad/s: "
        + ", ".join(f"{m:+.1f}" for m in margins) + " dB"
        + (f" (violated: {'; '.join(viol)})" if viol else "") + ". Bounds say nothing about "
        "nominal closed-loop stability, which fails (2a)",
        "holds at the design frequencies" if not viol else "does not hold"))
    info.update(templates=tpl, bounds=bnd)

    # -- 4. tracking models ---------------------------------------------------
    trk = phys.tracking_spec
    alpha, beta = trk.bound, trk.lower  # the spec file names α the upper bound
    w_grid = np.logspace(-3, 6, 4001)
    diff_db = 20 * np.log10(alpha.mag(w_grid) / beta.mag(w_grid))
    rows.append(Row(
        "4a", "\"α(s) and β(s) ... define the upper and lower tracking bound\", with "
        "α ≤ |FT| ≤ β (α the lower, β the upper)",
        f"|α|/|β| on {w_grid.size} log-spaced ω in [1e-3, 1e6] rad/s: from "
        f"{diff_db.min():+.3f} dB (at ω = {w_grid[np.argmin(diff_db)]:.3g}) to "
        f"{diff_db.max():+.3f} dB; |α| > |β| at {int(np.sum(diff_db > 0))} of {w_grid.size} "
        "points, so α ≤ |FT| ≤ β as written is an empty band",
        "does not hold (labels swapped: α is the upper bound)" if np.all(diff_db > 0)
        else "ambiguous"))

    t_end_models = 0.2
    models = {}
    for name, m in (("alpha", alpha), ("beta", beta)):
        num, den = m.num_den()
        models[name] = step_batch(num[None, :], den[None, :], t_end_models, 20001)
    ts_a = float(models["alpha"].settling_time[0])
    ts_b = float(models["beta"].settling_time[0])
    os_a = float(models["alpha"].overshoot_pct[0])
    os_b = float(models["beta"].overshoot_pct[0])
    pa = alpha.poles[alpha.poles.imag > 0][0]
    zeta_a = -pa.real / abs(pa)
    within_40ms = max(ts_a, ts_b) <= SETTLING_TARGET_S
    rows.append(Row(
        "4b", "\"Both transfer functions have settling time of forty seconds\"",
        f"5 % settling time (step_batch, {t_end_models:g} s window, 20001 samples): α "
        f"{fmt_t(ts_a)}, β {fmt_t(ts_b)}",
        "does not hold as printed (40 s); " + ("holds if read as 40 ms (ambiguous)"
                                               if within_40ms else "not 40 ms either")))
    rows.append(Row(
        "4c", "\"α(s) is underdamped (with overshoot of 20%)\"",
        f"α poles {fmt_roots(alpha.poles)} (ζ = {zeta_a:.3f}, ωn = {abs(pa):.4g} rad/s), "
        f"zero {fmt_roots(alpha.zeros)}; step overshoot {os_a:.2f} %",
        "holds" if abs(os_a - OVERSHOOT_TARGET_PCT) <= 1.0 else
        ("approximately holds" if abs(os_a - OVERSHOOT_TARGET_PCT) <= 3.0 else "does not hold")))
    beta_real = bool(np.all(np.abs(beta.poles.imag) == 0))
    rows.append(Row(
        "4d", "\"β(s) is critically damped\"",
        f"β poles {fmt_roots(beta.poles)} (all real: {beta_real}); step overshoot {os_b:.3g} %",
        "holds (real double pole, no overshoot; third order)" if beta_real and os_b < 1e-6
        else "does not hold"))
    info["models"] = models

    # -- 5. time domain ---------------------------------------------------------
    t_win = reports["paper_pid", "family"].step.t[-1]
    step_qft_prin = output_steps(pn_prin, pd_prin, g_qft, f_qft, t_win, keep=1)
    step_qft_phys = output_steps(pn_phys, pd_phys, g_qft, f_qft, t_win, keep=1)

    def leave_time(res, level=2.0) -> float:
        y = res.curves[0]
        bad = np.flatnonzero(~(np.abs(y) <= level))
        return float(res.t[bad[0]]) if bad.size else math.inf

    lt_prin, lt_phys = leave_time(step_qft_prin), leave_time(step_qft_phys)
    n_unst_nom = unstable_count([cl_prin, cl_phys])
    rows.append(Row(
        "5a", "Fig. 9, QFT, nominal plant: \"neither rises above ... 120% of the steady-state "
        "value, and both remain within 5% of steady-state after 40 ms\"",
        f"closed loop unstable on {n_unst_nom} of the 2 nominal plants (printed P, physical "
        f"nominal; 2a): y(t) leaves |y| ≤ 2 at t = {fmt_t(lt_prin)} (printed) and "
        f"{fmt_t(lt_phys)} (physical) and keeps growing, e-folding time 1/max Re p = "
        f"{fmt_t(1 / np.max(cl_prin.real))} and {fmt_t(1 / np.max(cl_phys.real))}",
        "does not hold" if n_unst_nom or max(lt_prin, lt_phys) < math.inf else "holds"))

    sp_prin = reports["paper_pid", "printed"].step
    sp_phys = reports["paper_pid", "nominal"].step
    fine = output_steps(pn_prin, pd_prin, g_pid, one, 0.005, 20001)
    ok_os = agrees(sp_prin.nominal_overshoot_pct, DESIGN_MD["pid_overshoot_pct"])
    pid_nom_ok = all(s.nominal_overshoot_pct <= OVERSHOOT_TARGET_PCT and
                     s.nominal_settling_time <= SETTLING_TARGET_S for s in (sp_prin, sp_phys))
    rows.append(Row(
        "5b", "Fig. 9, PID, nominal plant: same claim (≤ 120 %, within 5 % after 40 ms)",
        f"printed P: overshoot {sp_prin.nominal_overshoot_pct:.3g} % (DESIGN.md 0.24 %: "
        f"{agree_word(ok_os)}), 5 % settling {fmt_t(sp_prin.nominal_settling_time)} "
        f"(finer 5 ms window: {fine.overshoot_pct[0]:.3g} %, {fmt_t(fine.settling_time[0])}); "
        f"physical nominal: overshoot {sp_phys.nominal_overshoot_pct:.3g} %, settling "
        f"{fmt_t(sp_phys.nominal_settling_time)}",
        "holds" if pid_nom_ok else "does not hold"))

    stable_q = rep_f.n_plants - rep_f.n_unstable
    rows.append(Row(
        "5c", "Fig. 10: \"the QFT controller robustly satisfies the tracking specifications\"",
        f"{stable_q} of {rep_f.n_plants} closed loops of the family are stable (an unstable "
        "closed loop's step response diverges)",
        "does not hold" if stable_q < rep_f.n_plants else "holds"))

    st = rep_pf.step
    n_os = int(np.sum(st.overshoot_pct > OVERSHOOT_TARGET_PCT))
    n_ts = int(np.sum(st.settling_time > SETTLING_TARGET_S))
    n_miss = int(np.sum((st.overshoot_pct > OVERSHOOT_TARGET_PCT) |
                        (st.settling_time > SETTLING_TARGET_S)))
    num_u, den_u = effort_transfer(pn_fam, pd_fam, g_pid, one)
    impulse, num_up, den_up = split_impulsive(num_u, den_u)
    eff = step_batch(num_up, den_up, t_win, 2000)
    rows.append(Row(
        "5d", "Fig. 10: \"the PID controller cannot reach the tracking performance target in "
        "terms of either overshoot or settling time\"",
        f"family ({st.overshoot_pct.size} stable plants, window {fmt_t(t_win)}): overshoot "
        f"{st.overshoot_pct.min():.3g} … {st.overshoot_pct.max():.3g} % ({n_os} plants above "
        f"20 %), 5 % settling {fmt_t(st.settling_time.min())} … "
        f"{fmt_t(st.settling_time.max())} ({n_ts} plants beyond 40 ms), "
        f"{n_miss} plants miss a target. Voltage per unit (1 rad) step: an impulse of area "
        f"{impulse.min():.4g} … {impulse.max():.4g} V·s at t = 0 (improper PID), then peak |u| "
        f"{eff.peak_abs.min():.4g} … {eff.peak_abs.max():.4g} V in the window (qftsynth's "
        f"StepSummary reports peak_u = {st.peak_u.max()}, u_end = {st.u_end[0]})",
        "holds" if (n_os or n_ts) else "does not hold"))

    # -- 6. gain sweep ----------------------------------------------------------
    sweep = gain_sweep(pn_prin, pd_prin, g_qft)
    k_best, t_best, w_best = sweep["k_best"], sweep["t_best"], sweep["w_best"]
    d_best = Design(ZPK(k_best, g_qft.zeros, g_qft.poles), f_qft, problem=prin.name,
                    name="best gain")
    r_best = qftsynth.verify(prin, d_best, time_domain=False)
    ok_min = agrees(t_best, DESIGN_MD["min_max_t"])
    rows.append(Row(
        "6", "DESIGN.md: \"with the printed plant no gain of that pole-zero pattern brings "
        "max|T| below about 9.5\"",
        f"gain k of k(s+164.2)(s+29.08)(s+0.01498)/(s²(s+3.521)(s+4663)) on a log grid of "
        f"{sweep['n_k']} values per sign in ±[1e3, 1e12], then refined: closed loop stable "
        f"only for k in [{sweep['k_lo']:.4g}, {sweep['k_hi']:.4g}] "
        f"({sweep['n_stable_neg']} stable negative gains); over those, min max|T| = "
        f"{t_best:.4g} at k = {k_best:.4g} (peak at ω = {w_best:.4g} rad/s; {sweep['n_w']} "
        f"ω in [1e-3, 1e6], dense near the peak); verify on the dense grid at that k: "
        f"max|T| = {t_max(r_best):.4g}, "
        f"{r_best.n_unstable} unstable. Printed k = {g_qft.gain:.4g} is "
        f"{'inside' if sweep['k_lo'] <= g_qft.gain <= sweep['k_hi'] else 'outside'} the stable "
        f"range. DESIGN.md 9.5: {agree_word(ok_min)}",
        "holds" if round(t_best, 1) >= float(DESIGN_MD["min_max_t"]) else "does not hold"))
    info["sweep"] = sweep

    # -- 7. control effort ------------------------------------------------------
    t_long = 1.0
    eff_long = step_batch(num_up, den_up, t_long, 4000)
    half = step_batch(num_up, den_up, t_long / 2, 2000)
    slope = num_up[:, -1] / den_up[:, -2]  # u ≈ slope·t: U(s) = N/(s·(s·Q)), Q(0) = den[-2]
    growth = np.abs(eff_long.end) / np.maximum(np.abs(half.end), 1e-300)
    at_peak = np.abs(eff_long.end) >= 0.999 * eff_long.peak_abs
    den_zero = np.all(den_up[:, -1] == 0)
    rows.append(Row(
        "7", "(DESIGN.md physics) θ1/e_a has a zero at s = 0, so a constant angle needs an "
        "accelerating wheel: for a step the PID's voltage ramps without bound",
        f"u/r = G/(1+PG) keeps a pole at s = 0 for every plant: {bool(den_zero)}; PID on the "
        f"family, 1 s window: |u(1 s)| / |u(0.5 s)| = {growth.min():.3f} … {growth.max():.3f}, "
        f"|u(end)| is the peak of |u| for {int(at_peak.sum())} of {at_peak.size} plants "
        f"(the others peak in the initial kick, up to {eff_long.peak_abs.max():.4g} V); "
        f"u(1 s) = {eff_long.end.min():.4g} … {eff_long.end.max():.4g} V, ramp slope "
        f"(final-value theorem) {slope.min():.4g} … {slope.max():.4g} V/s per rad; in the "
        f"{fmt_t(t_win)} window: |u(end)|/peak|u| = "
        f"{float(np.min(np.abs(eff.end) / eff.peak_abs)):.3f} … "
        f"{float(np.max(np.abs(eff.end) / eff.peak_abs)):.3f}",
        "holds (u ramps without bound)" if den_zero and np.all(np.abs(slope) > 0)
        and np.all(growth > 1.5) else "does not hold"))
    info["effort"] = {"t": eff_long.t, "impulse": impulse}

    info.update(reports=reports, values=values, nominal_index=nominal_index,
                pn_fam=pn_fam, pd_fam=pd_fam, pn_prin=pn_prin, pd_prin=pd_prin,
                pn_phys=pn_phys, pd_phys=pd_phys, g_qft=g_qft, f_qft=f_qft, g_pid=g_pid,
                num_up=num_up, den_up=den_up, t_win=t_win, phys=phys,
                seconds=time.perf_counter() - t_start)
    return rows, info


def gain_sweep(pn: np.ndarray, pd: np.ndarray, g: ZPK, n_k: int = 3001, n_w: int = 4000
               ) -> dict:
    """max|T| over stable closed loops for G = k·(g's pole-zero pattern), k on a log grid."""
    shape = ZPK(1.0, g.zeros, g.poles)
    num_l, den_l = loop_polynomials(pn, pd, shape)
    w = np.logspace(-3, 6, n_w)

    def loop_at(w: np.ndarray) -> np.ndarray:
        s = 1j * w
        return np.polyval(pn[0], s) / np.polyval(pd[0], s) * shape.freqresp(w)

    lw_coarse = loop_at(w)

    def evaluate(ks: np.ndarray, w: np.ndarray = w, lw: np.ndarray = lw_coarse
                 ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        roots = batched_roots(den_l[0][None, :] + ks[:, None] * num_l[0][None, :])
        stable = np.array([np.all(r.real < 0) for r in roots])
        lk = ks[:, None] * lw[None, :]
        with np.errstate(divide="ignore", invalid="ignore"):
            t = np.abs(lk / (1 + lk))
        return stable, t.max(axis=1), w[np.argmax(t, axis=1)]

    k_pos = np.logspace(3, 12, n_k)
    stable, tm, _ = evaluate(k_pos)
    stable_neg, _, _ = evaluate(-k_pos)
    if not np.any(stable):
        return {"n_k": n_k, "n_w": n_w, "k_lo": math.nan, "k_hi": math.nan, "k_best": math.nan,
                "t_best": math.inf, "w_best": math.nan, "n_stable_neg": int(stable_neg.sum()),
                "k": k_pos, "t": tm, "stable": stable}
    i = int(np.argmin(np.where(stable, tm, np.inf)))
    _, _, w_peak = evaluate(k_pos[i:i + 1])
    # refine: gains between the grid neighbours, frequencies 20000 a decade near the peak
    fine_k = np.logspace(np.log10(k_pos[max(i - 1, 0)]), np.log10(k_pos[min(i + 1, n_k - 1)]),
                         401)
    w_fine = np.union1d(w, np.logspace(np.log10(w_peak[0]) - 0.5, np.log10(w_peak[0]) + 0.5,
                                       20001))
    st_f, tm_f, w_f = evaluate(fine_k, w_fine, loop_at(w_fine))
    j = int(np.argmin(np.where(st_f, tm_f, np.inf)))
    idx = np.flatnonzero(stable)
    # the stable interval's ends, refined by bisection on the grid neighbours
    k_lo = _edge(evaluate, k_pos[max(idx[0] - 1, 0)], k_pos[idx[0]])
    k_hi = _edge(evaluate, k_pos[idx[-1]], k_pos[min(idx[-1] + 1, n_k - 1)])
    return {"n_k": n_k, "n_w": w_fine.size, "k_lo": k_lo, "k_hi": k_hi, "k_best": float(fine_k[j]),
            "t_best": float(tm_f[j]), "w_best": float(w_f[j]),
            "n_stable_neg": int(stable_neg.sum()), "k": k_pos, "t": tm, "stable": stable}


def _edge(evaluate, a: float, b: float, iterations: int = 40) -> float:
    """Bisect (in log k) the stability boundary between grid neighbours a < b."""
    sa = bool(evaluate(np.array([a]))[0][0])
    for _ in range(iterations):
        m = math.sqrt(a * b)
        if bool(evaluate(np.array([m]))[0][0]) == sa:
            a = m
        else:
            b = m
    return math.sqrt(a * b)


# ---------------------------------------------------------------------------
# figures
# ---------------------------------------------------------------------------

def write_figures(info: dict, out: Path) -> list[Path]:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from qftsynth.io import plots

    paths = []

    def save(fig, name: str) -> None:
        p = out / name
        fig.tight_layout()
        fig.savefig(p, dpi=110)
        plt.close(fig)
        paths.append(p)

    phys = info["phys"]
    tpl, bnd = info["templates"], info["bounds"]
    g_qft, f_qft, g_pid = info["g_qft"], info["f_qft"], info["g_pid"]
    w_dense = np.union1d(np.logspace(-1, 4.5, 1500), bnd.omega)
    p0 = phys.plant.response(phys.plant.nominal_values()[None, :], w_dense).value[0]

    # Fig. 5: templates
    fig, ax = plt.subplots(figsize=(9, 7))
    plots.plot_templates(tpl, ax=ax, title=f"Fig. 5 — templates of the physical family "
                         f"({tpl.n_plants} plants: {tpl.sampling})")
    save(fig, "fig5_templates.png")

    # Fig. 6 / 7: bounds with the nominal plant and with the printed design's loop
    for name, g, title in (("fig6_bounds_plant.png", ZPK.constant(1.0),
                            "Fig. 6 — bounds and the nominal open-loop plant (G = 1)"),
                           ("fig7_bounds_design.png", g_qft,
                            "Fig. 7 — bounds and the printed design's nominal loop P0·G")):
        mag, ph = plots.nominal_loop(p0, g, w_dense)
        ph = ph - 360.0 * np.ceil(np.max(ph) / 360.0)  # the classic window [-360, 0]
        fig, ax = plt.subplots(figsize=(10, 7.5))
        plots.plot_nichols(bnd, loop=(w_dense, mag, ph), ax=ax, title=title,
                           loop_label="P0" if g.gain == 1 and g.poles.size == 0 else "P0·G")
        at_design = mag[np.isin(w_dense, bnd.omega)]
        lo, hi = ax.get_ylim()
        ax.set_ylim(min(lo, float(at_design.min()) - 10.0), hi)
        save(fig, name)

    # Fig. 8: (a) open-loop magnitudes of the family, (b) |F T| of the family with bounds
    reports = info["reports"]
    rep = reports["paper_qft", "family"]
    values = info["values"]
    rng = np.random.default_rng(1)
    pick = rng.choice(values.shape[0], size=min(300, values.shape[0]), replace=False)
    w8 = np.logspace(-1, 4.5, 800)
    resp = phys.plant.response(values[pick], w8).value
    p_prin = (info["pn_prin"][0] @ np.vander(1j * w8, 2).T) / \
        (info["pd_prin"][0] @ np.vander(1j * w8, 4).T)
    p_nom = phys.plant.response(phys.plant.nominal_values()[None, :], w8).value[0]
    fig, axes = plt.subplots(1, 2, figsize=(14, 5.5))
    for r in resp:
        axes[0].semilogx(w8, 20 * np.log10(np.abs(r)), color="tab:blue", lw=0.4, alpha=0.3)
    axes[0].semilogx(w8, 20 * np.log10(np.abs(p_nom)), "k", lw=1.8, label="physical nominal")
    axes[0].semilogx(w8, 20 * np.log10(np.abs(p_prin)), "r--", lw=1.8, label="printed P")
    axes[0].plot([], [], color="tab:blue", lw=1, label=f"family ({pick.size} of "
                 f"{values.shape[0]} plants)")
    axes[0].set_xlabel("ω [rad/s]")
    axes[0].set_ylabel("|P(jω)| [dB]")
    axes[0].set_title("Fig. 8a — open-loop plant magnitudes")
    axes[0].grid(True, which="both", alpha=0.3)
    axes[0].legend(fontsize=8)
    plots.plot_closed_loop(rep, "tracking", ax=axes[1],
                           title=f"Fig. 8b — |F T| of the family, printed G and F\n"
                           f"({rep.n_unstable} of {rep.n_plants} closed loops UNSTABLE); worst "
                           "tracking excess "
                           f"{rep.check('tracking').worst_excess_db:+.2f} dB")
    axes[1].set_ylim(-80, 15)
    axes[1].title.set_fontsize(10)
    save(fig, "fig8_frequency_response.png")

    # Fig. 9: nominal step responses, QFT vs PID (printed P and physical nominal)
    t_win = info["t_win"]
    one = ZPK.constant(1.0)
    fig, axes = plt.subplots(1, 2, figsize=(13, 5), sharey=True)
    for ax, (pn, pd, label) in zip(axes, ((info["pn_prin"], info["pd_prin"], "printed P"),
                                          (info["pn_phys"], info["pd_phys"],
                                           "physical nominal P")), strict=True):
        q = output_steps(pn, pd, g_qft, f_qft, t_win, 4000, keep=1)
        p = output_steps(pn, pd, g_pid, one, t_win, 4000, keep=1)
        yq = np.where(np.abs(q.curves[0]) < 1e3, q.curves[0], np.nan)
        ax.plot(p.t * 1e3, p.curves[0], "tab:blue", lw=1.8,
                label=f"PID: overshoot {p.overshoot_pct[0]:.2f} %, "
                f"settling {fmt_t(p.settling_time[0])}")
        ax.plot(q.t * 1e3, yq, "tab:red", lw=1.8, label="QFT (printed G, F): UNSTABLE")
        leave = np.flatnonzero(~(np.abs(q.curves[0]) <= 2.0))
        if leave.size:
            ax.annotate(f"QFT closed loop unstable (poles "
                        f"{fmt_roots(closed_loop_poles(pn, pd, g_qft)[0]).split(', ')[-1]}):\n"
                        f"|y| > 2 from t = {fmt_t(q.t[leave[0]])} on",
                        xy=(q.t[leave[0]] * 1e3, 1.5), xytext=(12, 0.55), fontsize=8,
                        color="tab:red", arrowprops={"arrowstyle": "->", "color": "tab:red"})
        _step_guides(ax)
        ax.set_title(f"Fig. 9 — nominal step responses, {label}")
        ax.set_xlabel("t [ms]")
        ax.legend(fontsize=8, loc="lower right")
    axes[0].set_ylabel("θ1 / r")
    axes[0].set_ylim(-0.3, 1.6)
    save(fig, "fig9_nominal_steps.png")

    # Fig. 10: family step responses, QFT vs PID, and the PID's voltage
    fig, axes = plt.subplots(1, 3, figsize=(18, 5.2))
    sub = pick[:40]
    q = output_steps(info["pn_fam"][sub], info["pd_fam"][sub], g_qft, f_qft, t_win, 2000,
                     keep=sub.size)
    for y in q.curves:
        axes[0].plot(q.t * 1e3, np.where(np.abs(y) < 1e3, y, np.nan), color="tab:red", lw=0.6)
    _step_guides(axes[0])
    axes[0].set_ylim(-0.3, 1.6)
    axes[0].set_xlim(0, t_win * 1e3)
    axes[0].set_title(f"Fig. 10 — QFT, family: {rep.n_unstable} of {rep.n_plants} closed "
                      "loops unstable", fontsize=10)
    axes[0].set_xlabel("t [ms]")
    axes[0].set_ylabel("θ1 / r")
    st = reports["paper_pid", "family"].step
    for k, y in enumerate(st.curves_y):
        axes[1].plot(st.t * 1e3, y, color="k" if k == 0 else "tab:blue",
                     lw=1.6 if k == 0 else 0.5, alpha=1 if k == 0 else 0.6)
    _step_guides(axes[1])
    axes[1].set_ylim(-0.3, 1.6)
    axes[1].set_title(f"Fig. 10 — PID, family ({st.overshoot_pct.size} stable plants): "
                      f"overshoot ≤ {st.overshoot_pct.max():.1f} %, settling ≤ "
                      f"{fmt_t(st.settling_time.max())}", fontsize=10)
    axes[1].set_xlabel("t [ms]")
    eff = step_batch(info["num_up"][sub], info["den_up"][sub], 1.0, 2000, keep=sub.size)
    for u in eff.curves:
        axes[2].plot(eff.t, u, color="tab:orange", lw=0.6)
    axes[2].set_title("PID voltage u(t) per rad of step, 1 s window\n(impulse at t = 0 not "
                      "drawn): ramps without bound", fontsize=10)
    axes[2].set_xlabel("t [s]")
    axes[2].set_ylabel("u [V]")
    axes[2].grid(True, alpha=0.3)
    save(fig, "fig10_family_steps.png")

    # the gain sweep of claim 6
    sw = info["sweep"]
    fig, ax = plt.subplots(figsize=(8, 4.5))
    ax.loglog(sw["k"], sw["t"], color="0.6", lw=1, label="max|T| (closed loop unstable)")
    ax.loglog(sw["k"], np.where(sw["stable"], sw["t"], np.nan), "tab:blue", lw=2,
              label="max|T| (closed loop stable)")
    ax.axhline(1.2, color="r", ls="--", lw=1, label="|T| ≤ 1.2")
    ax.axvline(float(g_qft.gain), color="k", ls=":", lw=1, label="printed gain 8440e6")
    ax.plot([sw["k_best"]], [sw["t_best"]], "o", color="tab:blue",
            label=f"min {sw['t_best']:.3g} at k = {sw['k_best']:.3g}")
    ax.set_xlabel("gain k")
    ax.set_ylabel("max over ω of |T(jω)|")
    ax.set_title("Printed G's pole-zero pattern on the printed P: gain sweep")
    ax.grid(True, which="both", alpha=0.3)
    ax.legend(fontsize=8)
    save(fig, "claim6_gain_sweep.png")
    return paths


def _step_guides(ax) -> None:
    ax.axhline(1.2, color="r", ls="--", lw=1, label="120 %")
    ax.axhline(1.05, color="g", ls=":", lw=1, label="±5 %")
    ax.axhline(0.95, color="g", ls=":", lw=1)
    ax.axvline(SETTLING_TARGET_S * 1e3, color="k", ls="-.", lw=1, label="40 ms")
    ax.grid(True, alpha=0.3)


# ---------------------------------------------------------------------------

def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--out", default="./qftsynth-out/paper/",
                        help="folder for figures and reproduction.md")
    args = parser.parse_args(argv)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    command = " ".join(shlex.quote(a) for a in [sys.executable, *sys.argv])
    print(f"reproduce with: {command}\n")
    t0 = time.perf_counter()
    rows, info = run()
    t_table = time.perf_counter() - t0
    figures = write_figures(info, out)
    elapsed = time.perf_counter() - t0
    setup = (f"Plant family: {SPEC_PHYSICAL.name} (Kb, Kt, Ra, JC2, m2 each in [nominal, 2 × "
             f"nominal]); verification set: {info['sampling']}; check grid: "
             f"{info['omega'].size} frequencies in [{info['omega'].min():.3g}, "
             f"{info['omega'].max():.3g}] rad/s. Printed plant: {SPEC_PRINTED.name}.")
    print(textwrap.fill(setup, 120) + "\n")
    print(wrap_table(rows))
    print(f"computed in {t_table:.1f} s; figures in {elapsed - t_table:.1f} s; "
          f"total {elapsed:.1f} s")
    print("wrote " + ", ".join(str(p) for p in [*figures, out / "reproduction.md"]))
    md = ["# The flywheel-inverted-pendulum paper, reproduced with qftsynth", "",
          f"Reproduce with `{command}`.", "", setup, "", markdown_table(rows), "",
          f"Computed in {elapsed:.1f} s.", "", "## Figures", ""]
    md += [f"![{p.stem}]({p.name})" for p in figures]
    (out / "reproduction.md").write_text("\n".join(md) + "\n", encoding="utf-8")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

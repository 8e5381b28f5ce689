"""Closed-loop quantities of a plant family under a fixed controller.

The kernels shared by the sampled check (:mod:`qftsynth.analysis.check`) and the
search over the parameter box (:mod:`qftsynth.analysis.worstcase`): the constrained
magnitudes |T|, |S|, |PS|, |GS| from kept-apart numerator and denominator
values, each spec's excess in dB, the loop polynomials of L = PG with exact
common factors of s cancelled, and the closed-loop poles with the stability
rule the certificate uses (for a measured family, whose poles are unknown,
the Nyquist verdict on its measured frequencies instead).

Takes: Problem, parameter rows, ZPK controller.  Returns: arrays.
"""

from __future__ import annotations

import numpy as np

from ..lti.nyquist import NyquistVerdict, measured_verdict
from ..lti.poly import batched_roots, pade_coefficients, trailing_zeros
from ..lti.tf import ZPK, polymul_rows
from ..model.measured import MeasuredPlant
from ..model.problem import Problem, Spec
from ..model.statespace import BatchSS, ClosedLoop, closed_loop, with_delay

__all__ = ["PADE_ORDER", "SPEC_KEY", "STABILITY_TOL", "closed_loop_magnitudes", "spec_excess",
           "spec_ratio", "spec_keys", "spec_key", "with_general",
           "loop_polynomials", "closed_loop_poles", "state_space_loops", "largest_real_part",
           "nyquist_stability", "closed_loop_sigma"]

#: relative distance from the imaginary axis below which a pole counts as unstable
STABILITY_TOL = 1e-9
#: order of the Padé approximant of a plant delay in the loop polynomials
PADE_ORDER = 6


#: the closed-loop magnitude each spec kind constrains (closed_loop_magnitudes keys)
SPEC_KEY = {"stability": "T", "tracking": "T", "output_disturbance": "S",
             "input_disturbance": "PS", "control_effort": "GS"}


def closed_loop_magnitudes(pn: np.ndarray, pd: np.ndarray, gn: np.ndarray, gd: np.ndarray,
                           keys: tuple[str, ...] = ("T", "S", "PS", "GS")
                           ) -> dict[str, np.ndarray]:
    """|T|, |S|, |PS|, |GS| from the numerator and denominator values of P and G.

    Parameters
    ----------
    pn, pd : ndarray, complex
        P(jω) numerator and denominator values, e.g. shape (n_plants, n_freq).
    gn, gd : ndarray, complex
        G(jω) numerator and denominator values, broadcastable against ``pn``.

    keys : the magnitudes wanted (default all four).

    Returns
    -------
    dict of ndarray
        Keys ``"T"``, ``"S"``, ``"PS"``, ``"GS"`` (those asked for), each of the
        broadcast shape; inf where the closed-loop denominator vanishes (a pole on
        the jω axis), since the values are never divided before they are combined.
    """
    pg, dg = pn * gn, pd * gd
    with np.errstate(divide="ignore", invalid="ignore"):
        inv = 1.0 / np.abs(pg + dg)
        make = {"T": lambda: np.abs(pg), "S": lambda: np.abs(dg),
                "PS": lambda: np.abs(pn * gd), "GS": lambda: np.abs(pd * gn)}
        return {k: make[k]() * inv for k in keys}


def spec_keys(specs) -> tuple[str, ...]:
    """The closed-loop magnitudes (:func:`closed_loop_magnitudes` keys) that these
    specs constrain, and T (the tracking spread needs it). General and margins
    specs are not among them: :func:`with_general` adds theirs."""
    return tuple(dict.fromkeys(["T"] + [SPEC_KEY[s.kind] for s in specs
                                        if not s.is_general]))


def spec_key(spec: Spec) -> str:
    """The magnitude key a spec reads: a :data:`SPEC_KEY`, or ``"general:<name>"``
    for a general or margins spec (its own |(A + B·G)/(C + D·G)|)."""
    return f"general:{spec.name}" if spec.is_general else SPEC_KEY[spec.kind]


def with_general(mags: dict, specs, problem: Problem, values: np.ndarray,
                 omega: np.ndarray, pn: np.ndarray, pd: np.ndarray, gn: np.ndarray,
                 gd: np.ndarray, *, grid: bool = True) -> dict:
    """``mags`` with |(A + B·G)/(C + D·G)| of every general and margins spec added
    under :func:`spec_key` (:func:`qftsynth.model.general.general_magnitude`: rows
    ``values`` on the grid ``omega``, or with ``grid=False`` row i at ω_i, with
    P = pn/pd and G = gn/gd there)."""
    from ..model.general import general_magnitude

    memo: dict = {}  # (the specs' shared denominators, formed once)
    for sp in specs:
        if sp.is_general:
            mags[spec_key(sp)] = general_magnitude(sp.terms, problem.plant, values, omega,
                                                   gn, gd, pn, pd, grid=grid, memo=memo)
    return mags


def spec_ratio(spec: Spec, mags: dict, fr: np.ndarray | None, omega: np.ndarray
               ) -> tuple[np.ndarray, np.ndarray]:
    """(constrained magnitude, excess as a ratio) of one spec: 10^(excess/20) of
    :func:`spec_excess` without its logarithms (0 outside the band, inf where
    undefined)."""
    active = spec.active(omega)[None, :]
    with np.errstate(divide="ignore", invalid="ignore"):
        if spec.kind == "tracking":
            mag = mags["T"] * np.abs(fr)[None, :]
            ratio = np.fmax(mag / spec.upper_mag(omega)[None, :],
                            spec.lower_mag(omega)[None, :] / mag)
        else:
            mag = mags[spec_key(spec)]
            ratio = mag / spec.upper_mag(omega)[None, :]
    ratio = np.where(np.isnan(ratio), np.inf, ratio)
    return mag, np.where(active, ratio, 0.0)


def spec_excess(spec: Spec, mags: dict, fr: np.ndarray | None, omega: np.ndarray
                ) -> tuple[np.ndarray, np.ndarray]:
    """(constrained magnitude, excess [dB]) of one spec.

    Parameters
    ----------
    spec : Spec
    mags : dict of ndarray, shape (n_plants, n_freq)
        From :func:`closed_loop_magnitudes`.
    fr : ndarray, shape (n_freq,), complex, or None
        F(jω) (tracking only).
    omega : ndarray, shape (n_freq,) [rad/s]
        The frequency of each column. Columns may equally be points (row i at
        its own ω): every weight is evaluated column by column.

    Returns
    -------
    mag, excess : ndarray, shape (n_plants, n_freq)
        ``excess`` is 20·log10(value/bound) (tracking: the larger of the upper
        and the lower violation), -inf outside the band, +inf where undefined.
    """
    mag, ratio = spec_ratio(spec, mags, fr, omega)
    with np.errstate(divide="ignore"):
        return mag, 20.0 * np.log10(ratio)


def loop_polynomials(problem: Problem, values: np.ndarray, g: ZPK
                     ) -> tuple[np.ndarray, np.ndarray, np.ndarray] | None:
    """Per plant: (numL, denL) of L = PG with common s^k cancelled, and the
    cancelled count k; None when the family has no polynomial form.

    Parameters
    ----------
    problem : Problem
    values : ndarray, shape (n, n_parameters)
    g : ZPK

    Returns
    -------
    num_l, den_l : ndarray, shape (n, length)
        Descending powers, padded to a common length; a plant delay enters as
        its Padé approximant of order :data:`PADE_ORDER`.
    common : ndarray of int, shape (n,)
    """
    polys = problem.plant.polynomials(values)
    if polys is None:
        return None
    pn, pd = polys
    delay = problem.plant.delays(values)
    if np.any(delay > 0):
        dn, dd = pade_coefficients(delay, PADE_ORDER)
        pn = polymul_rows(pn, dn)
        pd = polymul_rows(pd, dd)
    gz0 = int(np.sum(g.zeros == 0))
    gp0 = int(np.sum(g.poles == 0))
    gz = ZPK(g.gain, g.zeros[g.zeros != 0], g.poles[g.poles != 0])
    gnum, gden = gz.num_den()
    kn = trailing_zeros(pn)
    kd = trailing_zeros(pd)
    zl = kn + gz0
    pl = kd + gp0
    common = np.minimum(zl, pl)
    n = values.shape[0]
    length = max(pn.shape[1] + gnum.size, pd.shape[1] + gden.size) + 1
    num_l = np.zeros((n, length))
    den_l = np.zeros((n, length))
    for key in set(zip(kn.tolist(), kd.tolist(), common.tolist(), strict=True)):
        rows = np.flatnonzero((kn == key[0]) & (kd == key[1]) & (common == key[2]))
        a = pn[rows, :pn.shape[1] - key[0]] if key[0] else pn[rows]
        b = pd[rows, :pd.shape[1] - key[1]] if key[1] else pd[rows]
        nl = polymul_rows(a, gnum)
        dl = polymul_rows(b, gden)
        nl = np.pad(nl, ((0, 0), (0, key[0] + gz0 - key[2])))
        dl = np.pad(dl, ((0, 0), (0, key[1] + gp0 - key[2])))
        num_l[rows, length - nl.shape[1]:] = nl
        den_l[rows, length - dl.shape[1]:] = dl
    return num_l, den_l, common


def closed_loop_poles(problem: Problem, values: np.ndarray, g: ZPK,
                      loops: tuple | None = None) -> tuple[list[np.ndarray], bool]:
    """Closed-loop poles of every row, and whether they came from the loop polynomials.

    Parameters
    ----------
    problem : Problem
    values : ndarray, shape (n, n_parameters)
    g : ZPK
    loops : tuple, optional
        :func:`loop_polynomials` of the same rows, when already computed.

    Returns
    -------
    poles : list of ndarray of complex, one per row
    polynomial : bool
        False for a family with neither polynomial nor state-space form: its
        poles come from python-control's state-space feedback, one row at a time
        (no delay). A state-space family (True) has them as the eigenvalues of
        its closed-loop state matrices (:func:`state_space_loops`).

    Raises
    ------
    NotImplementedError
        A measured family (no model, no poles: see :func:`nyquist_stability`).
    """
    if isinstance(problem.plant, MeasuredPlant):
        raise NotImplementedError("a measured plant has no closed-loop poles: use "
                                  "nyquist_stability")
    if loops is None:
        loops = loop_polynomials(problem, values, g)
    if loops is not None:
        num_l, den_l, _ = loops
        return batched_roots(den_l + num_l), True
    groups = state_space_loops(problem, values, g)
    if groups is not None:
        poles: list[np.ndarray] = [np.zeros(0, complex)] * np.atleast_2d(values).shape[0]
        for rows, cl in groups:
            for i, p in zip(rows, cl.poles(), strict=True):
                poles[i] = p
        return poles, True
    import control

    out = []
    for row in np.atleast_2d(values):
        sys = problem.plant.lti(row[None, :])
        cl = control.feedback(control.series(g.to_control(), sys), 1)
        out.append(np.asarray(cl.poles(), dtype=complex))
    return out, False


def state_space_loops(problem: Problem, values: np.ndarray, g: ZPK
                      ) -> list[tuple[np.ndarray, ClosedLoop]] | None:
    """The closed loops of a state-space family's rows, or None for a family
    without state-space matrices.

    Returns
    -------
    list of (rows, ClosedLoop)
        ``rows`` (int array) index ``values``; one group for the rows without a
        delay, one for those with one (its Padé approximant of order
        :data:`PADE_ORDER` in series: one more block of states).
    """
    values = np.atleast_2d(np.asarray(values, dtype=float))
    mats = problem.plant.state_space(values)
    if mats is None:
        return None
    plant = BatchSS(*mats)
    delay = problem.plant.delays(values)
    out = []
    for rows in (np.flatnonzero(delay <= 0), np.flatnonzero(delay > 0)):
        if rows.size == 0:
            continue
        sys = plant.take(rows)
        if delay[rows[0]] > 0:
            sys = with_delay(sys, delay[rows], PADE_ORDER)
        out.append((rows, closed_loop(sys, g)))
    return out


def nyquist_stability(problem: Problem, values: np.ndarray, g: ZPK
                      ) -> NyquistVerdict | None:
    """The Nyquist verdict of every row's closed loop for a measured family, on its
    measured frequencies (:func:`qftsynth.lti.nyquist.measured_verdict`); None for a
    family with a model (its poles are computed instead).

    Parameters
    ----------
    problem : Problem
    values : ndarray, shape (n, n_parameters)
    g : ZPK

    Returns
    -------
    NyquistVerdict or None
    """
    plant = problem.plant
    if not isinstance(plant, MeasuredPlant):
        return None
    w = plant.omega
    return measured_verdict(plant.response(values, w).num, w, g,
                            unstable_poles=plant.unstable_poles,
                            integrators=plant.integrators)


def closed_loop_sigma(problem: Problem, values: np.ndarray, g: ZPK) -> np.ndarray:
    """Largest closed-loop pole real part per row [1/s], shape (n,), as
    :func:`largest_real_part` of :func:`closed_loop_poles`; for a measured family the
    Nyquist verdict's stand-in (−inf stable, +inf unstable or unknown)."""
    verdict = nyquist_stability(problem, values, g)
    if verdict is not None:
        return verdict.sigma()
    return largest_real_part(closed_loop_poles(problem, values, g)[0])


def largest_real_part(poles: list[np.ndarray]) -> np.ndarray:
    """Largest real part per row [1/s], shape (n,), raised to at least 0 when a pole
    lies within :data:`STABILITY_TOL`·max(1, |p|) of the imaginary axis (so that
    ``value < 0`` is the stability test); -inf for a row without poles."""
    out = np.empty(len(poles))
    for i, r in enumerate(poles):
        if r.size == 0:
            out[i] = -np.inf
            continue
        relative = np.max(r.real / np.maximum(1.0, np.abs(r)))
        out[i] = np.max(r.real) if relative < -STABILITY_TOL else max(np.max(r.real), 0.0)
    return out

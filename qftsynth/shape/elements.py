"""A controller as a list of elements, the way a loop shaper edits it.

The QFT Toolbox's ``lpshape`` builds G from elements: a gain, real poles and
zeros, complex pole and zero pairs (ζ, ωn), lead/lag networks (phase,
frequency), notches, integrators and differentiators. Each element but the
gain and the integrator/differentiator has unit gain at DC, so adding one
leaves the low-frequency loop where it was. This module maps such a list to
the zero-pole-gain form of design.json (CONTRACT §2) and back.

A sampled-data problem (CONTRACT §5) has its G in z: each element's s-plane
roots are mapped by z = e^{sT} (matched pole-zero) and scaled to the same DC
gain; an integrator is T/(z − 1), a differentiator (z − 1)/T. A real z-plane
root that no s-plane root maps to (on (−1, 0], e.g. a zero at z = −1) is an
element of its own, ``z_zero`` or ``z_pole``, with its location ``z``.

Takes: lists of element dicts ``{"kind": ..., <parameters>}`` (JSON) or a ZPK.
Returns: :class:`~qftsynth.lti.tf.ZPK`, element lists.

References
----------
Borghesani, C., Chait, Y., Yaniv, O. (2003). The QFT Frequency Domain Control
Design Toolbox for use with MATLAB, User's Guide (``lpshape``, ``pfshape``).
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np

from ..errors import SpecError
from ..lti.tf import ZPK

__all__ = ["KINDS", "PARAMETERS", "check_elements", "elements_to_zpk", "zpk_to_elements",
           "element_roots"]

#: element kind -> its parameters, in the order the page shows them
PARAMETERS: dict[str, tuple[str, ...]] = {
    "gain": ("k",),
    "real_zero": ("omega",),
    "real_pole": ("omega",),
    "complex_zero": ("zeta", "omega"),
    "complex_pole": ("zeta", "omega"),
    "lead_lag": ("phase_deg", "omega"),
    "notch": ("omega", "zeta_zero", "zeta_pole"),
    "integrator": ("order",),
    "differentiator": ("order",),
    "z_zero": ("z",),
    "z_pole": ("z",),
}
KINDS = tuple(PARAMETERS)
_ROOT_TOL = 1e-9  # relative: a z root this close to 1 is an integrator


def check_elements(elements: Any, key: str, digital: bool) -> list[dict]:
    """Validate an element list from JSON; return it with float parameters.

    Raises
    ------
    SpecError
        Naming ``key[i].parameter`` of the first malformed element.
    """
    if not isinstance(elements, list):
        raise SpecError("expected a list of elements {kind, parameters}", key=key)
    out = []
    for i, el in enumerate(elements):
        where = f"{key}[{i}]"
        if not isinstance(el, dict):
            raise SpecError("expected an object with 'kind'", key=where)
        kind = el.get("kind")
        if kind not in PARAMETERS:
            raise SpecError(f"unknown element kind {kind!r} (expected one of "
                            f"{', '.join(KINDS)})", key=f"{where}.kind")
        if kind in ("z_zero", "z_pole") and not digital:
            raise SpecError(f"{kind} is a z-plane root, for a sampled-data problem only",
                            key=f"{where}.kind")
        names = PARAMETERS[kind]
        unknown = set(el) - {"kind", *names}
        if unknown:
            raise SpecError(f"unknown key(s) {', '.join(sorted(unknown))} for a {kind} "
                            f"(expected {', '.join(names)})", key=where)
        clean: dict[str, Any] = {"kind": kind}
        for name in names:
            v = el.get(name)
            if isinstance(v, bool) or not isinstance(v, int | float) or not math.isfinite(v):
                raise SpecError(f"'{name}' must be a finite number, got {v!r}",
                                key=f"{where}.{name}")
            clean[name] = float(v)
        _check_ranges(clean, where)
        out.append(clean)
    return out


def _check_ranges(el: dict, where: str) -> None:
    kind = el["kind"]

    def bad(name: str, why: str) -> SpecError:
        return SpecError(f"'{name}' = {el[name]:g}: {why}", key=f"{where}.{name}")

    if kind == "gain" and el["k"] == 0:
        raise bad("k", "a zero gain opens the loop; use a small gain instead")
    if "omega" in el and el["omega"] == 0:
        raise bad("omega", "must be nonzero (an integrator or differentiator is its own "
                           "element)")
    if kind in ("complex_zero", "complex_pole", "lead_lag", "notch") and el["omega"] < 0:
        raise bad("omega", "must be > 0")
    for name in ("zeta", "zeta_zero", "zeta_pole"):
        if name in el and not -1.0 < el[name] < 1.0:
            raise bad(name, "a damping ratio of a complex pair lies in (-1, 1); a pair with "
                            "ζ ≥ 1 is two real roots")
    if kind == "lead_lag" and not (0 < abs(el["phase_deg"]) < 90.0):
        raise bad("phase_deg", "the phase of a lead (> 0) or lag (< 0) lies in (-90, 90), "
                               "nonzero")
    if kind in ("integrator", "differentiator") and \
            (el["order"] != int(el["order"]) or not 1 <= el["order"] <= 4):
        raise bad("order", "must be a whole number from 1 to 4")
    if kind in ("z_zero", "z_pole") and (el["z"] == 1.0 or abs(el["z"]) > 1e6):
        raise bad("z", "must be a real z-plane root other than 1 (that is an "
                       "integrator or differentiator)")


def element_roots(el: dict) -> tuple[list[complex], list[complex]]:
    """(zeros, poles) of one element in the s-plane (z-plane for ``z_zero``, ``z_pole``);
    an integrator's poles are at s = 0."""
    kind = el["kind"]
    if kind == "gain":
        return [], []
    if kind in ("real_zero", "real_pole"):
        r = [complex(-el["omega"])]
        return (r, []) if kind == "real_zero" else ([], r)
    if kind in ("complex_zero", "complex_pole"):
        r = _pair(el["zeta"], el["omega"])
        return (r, []) if kind == "complex_zero" else ([], r)
    if kind == "lead_lag":
        s = math.sin(math.radians(el["phase_deg"]))
        alpha = (1.0 + s) / (1.0 - s)
        wz, wp = el["omega"] / math.sqrt(alpha), el["omega"] * math.sqrt(alpha)
        return [complex(-wz)], [complex(-wp)]
    if kind == "notch":
        return _pair(el["zeta_zero"], el["omega"]), _pair(el["zeta_pole"], el["omega"])
    if kind in ("integrator", "differentiator"):
        r = [0j] * int(el["order"])
        return (r, []) if kind == "differentiator" else ([], r)
    r = [complex(el["z"])]
    return (r, []) if kind == "z_zero" else ([], r)


def _pair(zeta: float, omega: float) -> list[complex]:
    re, im = -zeta * omega, omega * math.sqrt(1.0 - zeta * zeta)
    return [complex(re, im), complex(re, -im)]


def elements_to_zpk(elements: list[dict], period: float | None = None) -> ZPK:
    """G of an element list: gain·Π(s − z)/Π(s − p), each element scaled to unit DC
    gain (integrators: 1/s, or T/(z − 1) at sampling period ``period``)."""
    gain: complex = 1.0
    zeros: list[complex] = []
    poles: list[complex] = []
    for el in elements:
        if el["kind"] == "gain":
            gain *= el["k"]
            continue
        z_plane = el["kind"] in ("z_zero", "z_pole")
        for roots, sign, out in zip(element_roots(el), (1, -1), (zeros, poles), strict=True):
            for r in roots:
                if period is not None and not z_plane:
                    r = complex(1.0) if r == 0 else complex(np.exp(r * period))
                if _at_dc(r, period):  # 1/s; T/(z − 1)
                    gain *= 1.0 if period is None else period ** -sign
                else:
                    gain /= _dc_value(r, period) ** sign
                out.append(r)
    return ZPK(float(gain.real) if isinstance(gain, complex) else float(gain),
               np.array(zeros, complex), np.array(poles, complex))


def _at_dc(r: complex, period: float | None) -> bool:
    """A root at s = 0 (z = 1)."""
    at = 0.0 if period is None else 1.0
    return abs(r - at) <= _ROOT_TOL * max(1.0, abs(r))


def _dc_value(r: complex, period: float | None) -> complex:
    """A root's factor at DC: (s − r) at s = 0, (z − r) at z = 1."""
    return -r if period is None else 1.0 - r


def zpk_to_elements(g: ZPK, period: float | None = None) -> list[dict]:
    """The element list of a zero-pole-gain G (its inverse is :func:`elements_to_zpk`,
    up to rounding): the DC-normalized gain first, then one element per real root,
    per conjugate pair, and the integrators or differentiators at s = 0 (z = 1)."""
    elements: list[dict] = []
    n_int = 0
    k: complex = g.gain
    for roots, sign, kind in ((g.zeros, 1, "zero"), (g.poles, -1, "pole")):
        for r in (complex(x) for x in roots):
            if _at_dc(r, period):
                n_int -= sign
                k *= 1.0 if period is None else period ** sign
                continue
            k *= _dc_value(r, period) ** sign
            if r.imag < 0:
                continue  # the pair's other member makes the element
            if period is not None and r.imag == 0 and r.real <= 0:
                elements.append({"kind": f"z_{kind}", "z": float(r.real)})
                continue
            s = r if period is None else complex(np.log(r)) / period
            if r.imag == 0:
                elements.append({"kind": f"real_{kind}", "omega": float(-s.real)})
            else:
                wn = abs(s)
                elements.append({"kind": f"complex_{kind}", "zeta": float(-s.real / wn),
                                 "omega": float(wn)})
    if n_int:
        elements.append({"kind": "integrator" if n_int > 0 else "differentiator",
                         "order": float(abs(n_int))})
    return [{"kind": "gain", "k": float(complex(k).real)}, *elements]

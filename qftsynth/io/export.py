"""A design's G and F as a MATLAB script (``design.m`` beside design.json).

The script defines ``G_zpk = zpk(z, p, k)`` with the design's roots exactly as
design.json holds them (the zero-pole-gain form keeps the digits that the
polynomial coefficients of a high-gain controller lose) and ``G = tf(G_zpk)``
for a transfer-function object; ``F_zpk`` and ``F`` likewise, or ``F = []``
when the design has no prefilter. A sampled design (CONTRACT §5) gets its
period: ``zpk(z, p, k, T)`` with z-plane roots. Comments give the problem, the
design's high-frequency gain khf and whether it is certified. It runs in
MATLAB with the Control System Toolbox and in Octave with its ``control``
package.

Every number is written as the shortest decimal that reads back as the same
double (Python's ``repr``), so the script's roots and gains are the design's,
bit for bit, and each complex pair is written as exact conjugates.

Takes: :class:`~qftsynth.Design` (and optionally its
:class:`~qftsynth.Report`).  Returns: the script's text, or writes it.
"""

from __future__ import annotations

import math
import os
from pathlib import Path
from typing import Any

from ..lti.tf import ZPK
from ..model.design import Design

__all__ = ["matlab_script", "write_matlab"]


def matlab_script(design: Design, problem_name: str | None = None, *,
                  report: Any | None = None) -> str:
    """The MATLAB (or Octave) script that defines the design's G and F.

    Parameters
    ----------
    design : Design
    problem_name : str, optional
        Named in the script's comments; default ``design.problem``.
    report : Report, optional
        Its ``certified`` is stated; without it, design.extra's ``certified`` (a
        design read from design.json or returned by the synthesizer), else "not
        verified".

    Returns
    -------
    str
        The script: ``G_zpk``, ``G``, ``F_zpk``, ``F`` (``F = []`` without a
        prefilter), and for a sampled design ``T`` [s].
    """
    name = problem_name if problem_name is not None else design.problem
    period = design.sampling_period
    var = "s" if period is None else "z"
    if report is not None:
        certified = "true" if report.certified else "false"
    elif isinstance(design.extra.get("certified"), bool):
        certified = "true" if design.extra["certified"] else "false"
    else:
        certified = "not verified"
    khf = design.high_frequency_gain
    khf_db = f"{design.khf_db:.2f} dB" if math.isfinite(design.khf_db) else "-inf dB"
    lines = [
        f"% qftsynth design '{_text(design.name)}' for problem '{_text(name)}'",
        f"% G({var}) = k*prod({var} - zeros)/prod({var} - poles): design.json's roots, exactly",
    ]
    if period is None:
        lines.append(f"% khf = {khf:.6g} ({khf_db}): the high-frequency gain, lim s^r G(s)")
    else:
        lines.append(f"% sampled at T = {_num(period)} s (z-plane roots); khf = |G(-1)| = "
                     f"{khf:.6g} ({khf_db}), the gain at the Nyquist frequency pi/T")
    lines.append(f"% certified: {certified}")
    fixed = design.extra.get("controller_fixed")
    if isinstance(fixed, dict):
        lines.append("% G includes the fixed elements of [controller] fixed (kept as given)")
    lines.append("")
    args = "" if period is None else ", T"
    if period is not None:
        lines.append(f"T = {_num(period)};")
    lines += [f"G_zpk = zpk({_roots(design.controller_zpk.zeros)}, "
              f"{_roots(design.controller_zpk.poles)}, {_num(design.controller_zpk.gain)}"
              f"{args});", "G = tf(G_zpk);"]
    if design.prefilter_zpk is None:
        lines += ["F_zpk = [];  % no prefilter in this design (F = 1 where one is needed)",
                  "F = [];"]
    else:
        f = design.prefilter_zpk
        lines += [f"F_zpk = zpk({_roots(f.zeros)}, {_roots(f.poles)}, {_num(f.gain)}{args});",
                  "F = tf(F_zpk);"]
    return "\n".join(lines) + "\n"


def write_matlab(design: Design, path: str | os.PathLike[str], *,
                 problem_name: str | None = None, report: Any | None = None) -> Path:
    """Write :func:`matlab_script` to ``path`` (e.g. ``out/design.m``); returns the path."""
    path = Path(path)
    path.write_text(matlab_script(design, problem_name, report=report), encoding="utf-8")
    return path


def _num(x: float) -> str:
    """The shortest decimal that reads back as the same double (MATLAB reads it too)."""
    x = float(x)
    if x == 0.0:
        return "0"
    return repr(x)


def _roots(roots) -> str:
    """A column vector of roots, design.json's order; each complex pair written from
    its upper member, so the two are exact conjugates (and tf() has real
    coefficients)."""
    ordered = ZPK(1.0, roots).to_dict()["zeros"]  # [re, im] pairs, design.json's order
    items = []
    for re, im in ordered:
        if im == 0.0:
            items.append(_num(re))
        elif im > 0.0:
            items += [f"{_num(re)}+{_num(im)}i", f"{_num(re)}-{_num(im)}i"]
    return "[" + "; ".join(items) + "]" if items else "[]"


def _text(value: str) -> str:
    """A name safe inside a MATLAB comment and quotes (one line)."""
    return " ".join(str(value).split()).replace("'", "''")

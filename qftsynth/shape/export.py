"""What ``qftsynth shape`` saves: design.json (CONTRACT §2), a ``[[hand_designs]]``
entry for the spec file (CONTRACT §1, §5) and the python-control expression of G
and F.

Takes: a Design (and the Report of its last check, if any).  Returns: text, and
the files written into the session's output folder only.
"""

from __future__ import annotations

import json
import math
import os
import re
from pathlib import Path

import numpy as np

from ..lti.tf import ZPK
from ..model.design import Design, MultiDesign, jsonable

__all__ = ["SAVE_NAME", "hand_design_toml", "control_expression", "write_saved",
           "safe_path", "atomic_write", "finite_or_none", "db_list"]

#: a saved design's file stem: letters, digits, '-' and '_' (no path, no dot)
SAVE_NAME = re.compile(r"^[A-Za-z0-9_-]{1,60}$")


def _num(x: float) -> str:
    return repr(float(x))


def _toml_root(r: complex) -> str:
    if r.imag == 0:
        return _num(r.real)
    return f'"{r.real:.17g}{r.imag:+.17g}j"'


def _toml_tf(z: ZPK) -> str:
    zeros = ", ".join(_toml_root(complex(r)) for r in z.zeros)
    poles = ", ".join(_toml_root(complex(r)) for r in z.poles)
    return f"{{ gain = {_num(z.gain)}, zeros = [{zeros}], poles = [{poles}] }}"


def hand_design_toml(design: Design | MultiDesign, name: str) -> str:
    """A ``[[hand_designs]]`` table to paste into the spec file; for a sampled problem
    its roots are z-plane roots (CONTRACT §5); a multi-loop design's ``controllers``
    (and ``prefilters``) lists (CONTRACT §8)."""
    if isinstance(design, MultiDesign):
        lines = ["[[hand_designs]]", "# made with qftsynth shape", f'name = "{name}"',
                 "controllers = ["] + [f"  {_toml_tf(g)}," for g in design.controllers] + ["]"]
        if design.prefilters is not None:
            lines += ["prefilters = ["] + [f"  {_toml_tf(f)}," for f in design.prefilters] \
                + ["]"]
        return "\n".join(lines) + "\n"
    lines = ["[[hand_designs]]",
             f"# made with qftsynth shape; G{'(z)' if design.sampling_period else '(s)'}"
             f" = {design.controller_zpk.describe('z' if design.sampling_period else 's')}",
             f'name = "{name}"',
             f"controller = {_toml_tf(design.controller_zpk)}"]
    if design.prefilter_zpk is not None:
        lines.append(f"prefilter = {_toml_tf(design.prefilter_zpk)}")
    return "\n".join(lines) + "\n"


def _py_root(r: complex) -> str:
    if r.imag == 0:
        return _num(r.real)
    return f"complex({_num(r.real)}, {_num(r.imag)})"


def _py_tf(z: ZPK, period: float | None) -> str:
    zeros = ", ".join(_py_root(complex(r)) for r in z.zeros)
    poles = ", ".join(_py_root(complex(r)) for r in z.poles)
    dt = "" if period is None else f", {_num(period)}"
    return f"control.zpk([{zeros}], [{poles}], {_num(z.gain)}{dt})"


def control_expression(design: Design | MultiDesign) -> str:
    """A Python script defining ``G`` (and ``F``) as python-control transfer functions
    (``control.zpk``; discrete-time at the sampling period for a digital design); for
    a multi-loop design the lists ``g`` and ``f``, one per loop."""
    if isinstance(design, MultiDesign):
        lines = ["import control", "", f"# {design.problem}: made with qftsynth shape",
                 "g = [" + ", ".join(_py_tf(g, None) for g in design.controllers) + "]",
                 "f = None" if design.prefilters is None else
                 "f = [" + ", ".join(_py_tf(f, None) for f in design.prefilters) + "]"]
        if design.precompensator is not None:  # G = Gα·diag(g) (CONTRACT §8, method 2)
            lines += ["# the pre-compensator Gα of [loops] precompensator; G = Gα·diag(g)",
                      "galpha = [" + ", ".join("[" + ", ".join(_py_tf(a, None) for a in row)
                                               + "]" for row in design.precompensator) + "]",
                      "G = [[galpha[i][j] * g[j] for j in range(len(g))] "
                      "for i in range(len(g))]"]
        return "\n".join(lines) + "\n"
    t = design.sampling_period
    lines = ["import control", "",
             f"# {design.problem}: made with qftsynth shape",
             f"G = {_py_tf(design.controller_zpk, t)}"]
    lines.append("F = None" if design.prefilter_zpk is None
                 else f"F = {_py_tf(design.prefilter_zpk, t)}")
    return "\n".join(lines) + "\n"


def safe_path(folder: Path, filename: str) -> Path:
    """``folder/filename``, refused unless it stays directly inside ``folder``."""
    folder = folder.resolve()
    path = (folder / filename).resolve()
    if path.parent != folder:
        raise ValueError(f"{filename!r} is not a file name inside {folder}")
    return path


def atomic_write(path: Path, text: str) -> None:
    """Write ``text`` to ``path`` through a temporary file in the same folder, so a
    crash leaves either the old file or the new one."""
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp")
    tmp.write_text(text, encoding="utf-8")
    os.replace(tmp, path)


def write_saved(folder: Path, name: str, design: Design | MultiDesign, report=None
                ) -> dict[str, str]:
    """Write ``name.json`` (design.json, with the certificate of ``report`` when it is
    the current design's), ``name-hand.toml`` and ``name-control.py`` into ``folder``;
    return {kind: path}."""
    if not SAVE_NAME.match(name):
        raise ValueError(f"save name {name!r}: use letters, digits, '-' and '_' only")
    data = jsonable(design.to_dict(report))
    out = {}
    for kind, filename, text in (
            ("design_json", f"{name}.json", json.dumps(data, indent=2) + "\n"),
            ("hand_design_toml", f"{name}-hand.toml", hand_design_toml(design, name)),
            ("python_control", f"{name}-control.py", control_expression(design))):
        path = safe_path(folder, filename)
        atomic_write(path, text)
        out[kind] = str(path)
    return out


def finite_or_none(x: float) -> float | None:
    """A float for JSON: NaN and ±inf become None."""
    x = float(x)
    return x if math.isfinite(x) else None


def db_list(values: np.ndarray) -> list:
    """20·log10|values| as a JSON list (None where not finite)."""
    with np.errstate(divide="ignore", invalid="ignore"):
        db = 20.0 * np.log10(np.abs(np.asarray(values)))
    return [finite_or_none(v) for v in db.ravel()]

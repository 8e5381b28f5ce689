"""Designs (controller G and prefilter F) and the design.json format.

Takes: ZPK or python-control transfer functions.  Returns: :class:`Design`, or
for a multi-loop problem :class:`MultiDesign` (a controller per loop, CONTRACT
§8); reads and writes ``design.json`` (CONTRACT §2, format ``qftsynth.design/1``).
"""

from __future__ import annotations

import json
import math
import os
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from ..errors import SpecError
from ..lti.tf import ZPK

__all__ = ["Design", "MultiDesign", "DESIGN_FORMAT", "load_design", "hand_design",
           "multiloop_hand_design", "jsonable", "zpk_from_json"]

DESIGN_FORMAT = "qftsynth.design/1"
# written from a Report's box search (qftsynth.analysis.worstcase), beside "checks"
_BOX_KEYS = ("certified_on_samples", "box_worst_case", "box_search")


@dataclass(frozen=True)
class Design:
    """A controller G(s) and an optional prefilter F(s).

    Attributes
    ----------
    controller_zpk : ZPK
    prefilter_zpk : ZPK or None
    problem : str
        Name of the problem it was designed for.
    name : str
        Label (a hand design's name, "synth", a file name).
    extra : dict
        Further keys kept from / written to design.json (certificate, timings…).
    sampling_period : float or None
        A digital design (CONTRACT §5): G(z) and F(z) with z-plane roots at this
        period [s]; None: continuous.
    """

    controller_zpk: ZPK
    prefilter_zpk: ZPK | None = None
    problem: str = ""
    name: str = ""
    extra: dict = field(default_factory=dict)
    sampling_period: float | None = None

    def __post_init__(self) -> None:
        t = self.sampling_period
        if t is not None and (isinstance(t, bool) or not isinstance(t, int | float)
                              or not math.isfinite(t) or t <= 0):
            raise SpecError(f"sampling_period must be a finite number of seconds > 0, got "
                            f"{t!r}", key="sampling_period")

    @classmethod
    def from_tf(cls, controller: object, prefilter: object | None = None, **kwargs: Any
                ) -> Design:
        """From python-control transfer functions (or anything :func:`as_zpk` takes)."""
        from .problem import as_zpk

        return cls(as_zpk(controller, "controller"),
                   None if prefilter is None else as_zpk(prefilter, "prefilter"), **kwargs)

    @property
    def controller(self):
        """G(s) (or G(z), dt = the sampling period) as a ``control.TransferFunction``."""
        return _to_control(self.controller_zpk, self.sampling_period)

    @property
    def prefilter(self):
        """F as a ``control.TransferFunction``, or None."""
        return None if self.prefilter_zpk is None else \
            _to_control(self.prefilter_zpk, self.sampling_period)

    @property
    def high_frequency_gain(self) -> float:
        """lim s^r G(s), r = #poles − #zeros (the zpk gain); for a digital design
        |G(−1)|, the gain at the Nyquist frequency."""
        if self.sampling_period is not None:
            from .wplane import nyquist_gain

            return nyquist_gain(self.controller_zpk)
        return self.controller_zpk.gain

    def controller_response(self, omega: np.ndarray) -> np.ndarray:
        """G at s = jω, or for a digital design at z = e^{jωT} (ω [rad/s])."""
        return _response(self.controller_zpk, omega, self.sampling_period)

    def prefilter_response(self, omega: np.ndarray) -> np.ndarray | None:
        """F likewise, or None."""
        return None if self.prefilter_zpk is None else \
            _response(self.prefilter_zpk, omega, self.sampling_period)

    @property
    def khf_db(self) -> float:
        return 20.0 * math.log10(abs(self.high_frequency_gain)) if self.high_frequency_gain \
            else -math.inf

    def to_dict(self, report: Any | None = None) -> dict:
        """design.json content (CONTRACT §2); with a Report, its certificate too.

        Beyond the contract's keys, a report with a box search adds
        ``certified_on_samples`` (the sampled certificate alone),
        ``box_worst_case`` (one entry per spec, in the order of ``checks``:
        ``excess_db``, ``omega`` [rad/s], ``parameters``, ``held``, the sampled
        worst beside them, ``evaluations`` and ``local_maxima``) and
        ``box_search`` (``held``, ``seconds``, ``tracking_spread``,
        ``closed_loop_poles`` with ``max_real_part`` [1/s], and the method).
        """
        out: dict[str, Any] = {
            "format": DESIGN_FORMAT,
            "problem": self.problem,
            "name": self.name,
            "controller": self.controller_zpk.to_dict(),
            "prefilter": None if self.prefilter_zpk is None else self.prefilter_zpk.to_dict(),
            "high_frequency_gain": self.high_frequency_gain,
            "sampling_period": self.sampling_period,
        }
        out.update({k: v for k, v in self.extra.items() if k not in out})
        if report is not None:
            out["certified"] = bool(report.certified)
            out["checks"] = [c.to_dict() for c in report.checks + report.step_checks]
            out["family_stability"] = report.stability_dict()
            out["verification"] = report.sampling_dict()
            # a box result read from an older design.json must not outlive a new check
            for key in _BOX_KEYS:
                out.pop(key, None)
            box = getattr(report, "box", None)
            if box is not None:
                out["certified_on_samples"] = bool(report.certified_on_samples)
                out["box_worst_case"] = [c.to_dict() for c in box.specs]
                out["box_search"] = box.to_dict()
        return out

    def save(self, path: str | os.PathLike[str], report: Any | None = None) -> None:
        Path(path).write_text(json.dumps(jsonable(self.to_dict(report)), indent=2) + "\n")


def jsonable(obj: Any) -> Any:
    if isinstance(obj, dict):
        return {str(k): jsonable(v) for k, v in obj.items()}
    if isinstance(obj, list | tuple):
        return [jsonable(v) for v in obj]
    if isinstance(obj, np.generic):
        obj = obj.item()
    if isinstance(obj, float) and not math.isfinite(obj):
        return None if math.isnan(obj) else ("inf" if obj > 0 else "-inf")
    if isinstance(obj, np.ndarray):
        return jsonable(obj.tolist())
    return obj


def hand_design(problem: Any, hand: Any) -> Design:
    """A spec's ``[[hand_designs]]`` entry (a HandDesign, or its name) as a Design
    of that problem (in z at the problem's period for a sampled problem)."""
    if isinstance(hand, str):
        hand = problem.hand_design(hand)
    period = problem.digital.period if problem.digital is not None else None
    return Design(hand.controller, hand.prefilter, problem=problem.name, name=hand.name,
                  sampling_period=period)


def load_design(path: str | os.PathLike[str]) -> Design:
    """Read a design.json.

    Raises
    ------
    SpecError
        Unreadable file, invalid JSON, wrong format tag, or malformed roots.
    """
    file = str(path)
    try:
        text = Path(path).read_text(encoding="utf-8")
    except (OSError, UnicodeDecodeError) as exc:
        raise SpecError(f"cannot read design file ({getattr(exc, 'strerror', None) or exc})",
                        file=file) from None
    try:
        data = json.loads(text)
    except json.JSONDecodeError as exc:
        raise SpecError(f"invalid JSON: {exc}", file=file) from None
    except RecursionError:
        raise SpecError("invalid JSON: nested too deeply", file=file) from None
    if not isinstance(data, dict):
        raise SpecError("design file must hold a JSON object", file=file)
    fmt = data.get("format")
    if fmt != DESIGN_FORMAT:
        raise SpecError(f"unknown design format {fmt!r} (expected '{DESIGN_FORMAT}')",
                        file=file, key="format")
    if "controllers" in data and "controller" not in data:
        return _multi_from_json(data, file)
    if "controller" not in data:
        raise SpecError("missing required key", file=file, key="controller")
    g = zpk_from_json(data["controller"], file, "controller")
    f = None
    if data.get("prefilter") is not None:
        f = zpk_from_json(data["prefilter"], file, "prefilter")
    extra = {k: v for k, v in data.items()
             if k not in ("format", "problem", "name", "controller", "prefilter",
                          "high_frequency_gain", "sampling_period")}
    problem = data.get("problem", "")
    name = data.get("name", "") or Path(file).name
    if not isinstance(problem, str) or not isinstance(name, str):
        raise SpecError("'problem' and 'name' must be strings", file=file)
    period = data.get("sampling_period")
    try:
        return Design(g, f, problem=problem, name=name, extra=extra, sampling_period=period)
    except SpecError as exc:
        raise SpecError(exc.message, file=file, key="sampling_period") from None


@dataclass(frozen=True)
class MultiDesign:
    """The controllers of a multi-loop problem (CONTRACT §8): G = diag(g_1 … g_n) and
    F = diag(f_i) of the tracked loops, or a cascade's [g1 outer, g2 inner] and the
    outer reference's prefilter.

    Attributes
    ----------
    controllers : tuple of ZPK
        One per loop, loop 1 first.
    prefilters : tuple of ZPK or None
        One per tracked loop (:attr:`MultiLoopProblem.tracking_loops`), or None.
    loop_order : tuple of int or None
        The order the loops were designed in (zero-based), if known.
    problem, name, extra : as :class:`Design`
    precompensator : n × n tuple of ZPK, or None
        Gα of a non-diagonal controller G = Gα·diag(controllers)
        (:mod:`qftsynth.model.precompensator`); None: G = diag(controllers).
    """

    controllers: tuple[ZPK, ...]
    prefilters: tuple[ZPK, ...] | None = None
    loop_order: tuple[int, ...] | None = None
    problem: str = ""
    name: str = ""
    extra: dict = field(default_factory=dict)
    precompensator: tuple[tuple[ZPK, ...], ...] | None = None

    def __post_init__(self) -> None:
        object.__setattr__(self, "controllers", tuple(self.controllers))
        if not self.controllers:
            raise SpecError("a multi-loop design needs at least one controller",
                            key="controllers")
        if self.prefilters is not None:
            object.__setattr__(self, "prefilters", tuple(self.prefilters))
        if self.loop_order is not None:
            object.__setattr__(self, "loop_order", tuple(int(i) for i in self.loop_order))
        if self.precompensator is not None:
            n = len(self.controllers)
            alpha = tuple(tuple(row) for row in self.precompensator)
            if len(alpha) != n or any(len(row) != n for row in alpha):
                raise SpecError(f"the pre-compensator must be {n}×{n} (one row and column "
                                "per controller)", key="precompensator")
            object.__setattr__(self, "precompensator", alpha)

    @classmethod
    def from_tf(cls, controllers, prefilters=None, **kwargs: Any) -> MultiDesign:
        """From python-control transfer functions (or anything :func:`as_zpk` takes)."""
        from .problem import as_zpk

        return cls(tuple(as_zpk(g, f"controller {i + 1}") for i, g in enumerate(controllers)),
                   None if prefilters is None else
                   tuple(as_zpk(f, f"prefilter {i + 1}") for i, f in enumerate(prefilters)),
                   **kwargs)

    @property
    def sampling_period(self) -> None:
        """Multi-loop designs are continuous."""
        return None

    @property
    def high_frequency_gains(self) -> tuple[float, ...]:
        """Each loop's khf, lim s^r g_i(s) (the zpk gain)."""
        return tuple(g.gain for g in self.controllers)

    @property
    def khf_db(self) -> tuple[float, ...]:
        """Each loop's khf [dB] (their sum is the synthesizer's objective)."""
        return tuple(20.0 * math.log10(abs(k)) if k else -math.inf
                     for k in self.high_frequency_gains)

    def to_dict(self, report: Any | None = None) -> dict:
        """design.json content (CONTRACT §8): ``controllers``, ``prefilters`` (or null),
        ``loop_order`` (1-based, or null), ``high_frequency_gain`` the list of each
        loop's; with a report, its certificate in the keys a SISO check writes."""
        out: dict[str, Any] = {
            "format": DESIGN_FORMAT,
            "problem": self.problem,
            "name": self.name,
            "controllers": [g.to_dict() for g in self.controllers],
            "prefilters": None if self.prefilters is None
            else [f.to_dict() for f in self.prefilters],
            "loop_order": None if self.loop_order is None
            else [i + 1 for i in self.loop_order],
            "high_frequency_gain": list(self.high_frequency_gains),
            "khf_db": list(self.khf_db),
            "sampling_period": None,
        }
        if self.precompensator is not None:
            from .precompensator import controller_matrix

            out["precompensator"] = [[g.to_dict() for g in row] for row in self.precompensator]
            out["controller_matrix"] = [[g.to_dict() for g in row] for row in
                                        controller_matrix(self.precompensator,
                                                          self.controllers)]
        out.update({k: v for k, v in self.extra.items() if k not in out})
        if report is not None:
            out.update(report.to_dict())
        return out

    def save(self, path: str | os.PathLike[str], report: Any | None = None) -> None:
        Path(path).write_text(json.dumps(jsonable(self.to_dict(report)), indent=2) + "\n")


def multiloop_hand_design(problem: Any, hand: Any) -> MultiDesign:
    """A multi-loop spec's ``[[hand_designs]]`` entry (or its name) as a MultiDesign."""
    if isinstance(hand, str):
        hand = problem.hand_design(hand)
    return MultiDesign(hand.controllers, hand.prefilters, problem.loop_order,
                       problem=problem.name, name=hand.name,
                       precompensator=getattr(problem, "precompensator", None))


def _multi_from_json(data: dict, file: str) -> MultiDesign:
    """A multi-loop design.json (``controllers`` instead of ``controller``)."""
    if data.get("controller") is not None or data.get("prefilter") is not None:
        raise SpecError("a multi-loop design has 'controllers' and 'prefilters' (lists), "
                        "not 'controller' or 'prefilter'", file=file, key="controller")
    lists = {}
    for key in ("controllers", "prefilters"):
        raw = data.get(key)
        if raw is None and key == "prefilters":
            lists[key] = None
            continue
        if not isinstance(raw, list) or not raw:
            raise SpecError("expected a non-empty list of {gain, zeros, poles} objects "
                            + ("(one per loop)" if key == "controllers" else "or null"),
                            file=file, key=key)
        lists[key] = tuple(zpk_from_json(x, file, f"{key}[{i}]") for i, x in enumerate(raw))
    order = data.get("loop_order")
    if order is not None:
        n = len(lists["controllers"])
        if not (isinstance(order, list) and all(isinstance(i, int) and not isinstance(i, bool)
                                                for i in order)
                and sorted(order) == list(range(1, n + 1))):
            raise SpecError(f"expected a list of every loop once (1 … {n}) or null, got "
                            f"{order!r}", file=file, key="loop_order")
        order = tuple(i - 1 for i in order)
    problem = data.get("problem", "")
    name = data.get("name", "") or Path(file).name
    if not isinstance(problem, str) or not isinstance(name, str):
        raise SpecError("'problem' and 'name' must be strings", file=file)
    if data.get("sampling_period") is not None:
        raise SpecError("multi-loop designs are continuous: sampling_period must be null",
                        file=file, key="sampling_period")
    alpha = data.get("precompensator")
    if alpha is not None:
        n = len(lists["controllers"])
        if not (isinstance(alpha, list) and len(alpha) == n and
                all(isinstance(row, list) and len(row) == n for row in alpha)):
            raise SpecError(f"expected an {n}×{n} matrix (a list of rows) of {{gain, zeros, "
                            "poles}} objects or null", file=file, key="precompensator")
        alpha = tuple(tuple(zpk_from_json(x, file, f"precompensator[{i}][{j}]")
                            for j, x in enumerate(row)) for i, row in enumerate(alpha))
    extra = {k: v for k, v in data.items()
             if k not in ("format", "problem", "name", "controllers", "prefilters",
                          "loop_order", "high_frequency_gain", "khf_db", "sampling_period",
                          "controller", "prefilter", "precompensator", "controller_matrix")}
    return MultiDesign(lists["controllers"], lists["prefilters"], order, problem=problem,
                       name=name, extra=extra, precompensator=alpha)


def _response(zpk: ZPK, omega: np.ndarray, period: float | None) -> np.ndarray:
    omega = np.asarray(omega, float)
    if period is None:
        return zpk.freqresp(omega)
    return zpk(np.exp(1j * omega * period))


def _to_control(zpk: ZPK, period: float | None):
    if period is None:
        return zpk.to_control()
    import control

    num, den = zpk.num_den()
    return control.tf(num, den, period)


def zpk_from_json(obj: Any, file: str, key: str) -> ZPK:
    if not isinstance(obj, dict):
        raise SpecError("expected an object {gain, zeros, poles}", file=file, key=key)
    unknown = set(obj) - {"gain", "zeros", "poles"}
    if unknown:
        raise SpecError(f"unknown key(s) {', '.join(sorted(unknown))} (expected gain, zeros, "
                        "poles)", file=file, key=key)
    gain = obj.get("gain")
    if isinstance(gain, bool) or not isinstance(gain, int | float) or not math.isfinite(gain):
        raise SpecError("'gain' must be a finite number", file=file, key=key)
    roots = {}
    for part in ("zeros", "poles"):
        raw = obj.get(part, [])
        if not isinstance(raw, list):
            raise SpecError(f"'{part}' must be a list of [re, im] pairs", file=file, key=key)
        vals = []
        for r in raw:
            if not (isinstance(r, list) and len(r) == 2 and all(
                    isinstance(x, int | float) and not isinstance(x, bool) and math.isfinite(x)
                    for x in r)):
                raise SpecError(f"'{part}' entries must be [re, im] pairs of finite numbers, "
                                f"got {r!r}", file=file, key=key)
            vals.append(complex(r[0], r[1]))
        roots[part] = np.array(vals, dtype=complex)
    try:
        return ZPK(float(gain), roots["zeros"], roots["poles"])
    except ValueError as exc:
        raise SpecError(f"invalid {key}: {exc}", file=file, key=key) from None

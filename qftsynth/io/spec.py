"""Spec files (TOML) → :class:`~qftsynth.Problem`.

The format is CONTRACT §1. The file is read with :mod:`tomllib`; every
table is checked for missing and unknown keys (with the nearest valid key
suggested), every number for finiteness, every transfer function for
properness, and the plant for finite, proper coefficients at every
parameter sample that templates or verification will use. Errors are
:class:`~qftsynth.errors.SpecError` naming the file, the table and the key.

Limits beyond the format itself: integers must fit TOML's 64 bits;
frequencies lie in [1e-12, 1e12] rad/s; no sample set (design templates,
vertices, verification grid, random verification samples) may exceed
250,000 plants, so that loading a file never allocates without bound.

Takes: a path (or TOML text).  Returns: :class:`Problem`.
"""

from __future__ import annotations

import difflib
import math
import os
import tomllib
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import numpy as np

from ..errors import SpecError
from ..lti.tf import ZPK, zpk_product
from ..model.expr import parse_expression
from ..model.general import TERM_KEYS, FamilyTF, GeneralTerms, known_names
from ..model.measured import MeasuredPlant, read_frd_csv
from ..model.multiloop import MultiLoopProblem
from ..model.plant import ExpressionPlant, Parameter, PlantFamily, sample_parameters
from ..model.problem import (
    SPEC_TYPES,
    ControllerStructure,
    DigitalLoop,
    HandDesign,
    PrefilterStructure,
    Problem,
    Sampling,
    Spec,
    VerificationSampling,
)
from ..model.statespace import StateSpacePlant
from ..model.steptargets import StepTargets, TrackingModels, derive_tracking_models
from .multispec import is_multiloop, multiloop_problem

__all__ = ["load_spec", "loads_spec", "parse_tf", "entry_table"]

_TOP_KEYS = {"name", "description", "plant", "templates", "frequencies", "specs",
             "controller", "prefilter", "hand_designs", "verification", "sampling"}
_SAMPLING_KEYS = {"period", "computation_delay", "anti_aliasing"}
_DISCRETIZE = ("tustin", "zoh", "matched")
# The forms a [plant] may take: (required keys, optional keys) of each. A plant
# has the keys of exactly one form, plus the common ones.
_PLANT_FORMS = {
    "transfer-function": (("num", "den"), ()),
    "state-space": (("A", "B", "C"), ("D",)),
}
_PLANT_COMMON = {"delay", "let", "parameters"}
_PLANT_KEYS = _PLANT_COMMON.union(*(set(r) | set(o) for r, o in _PLANT_FORMS.values()))
# the data form of [plant] (CONTRACT §7): measured frequency responses
_MEASURED_KEYS = {"data", "unstable_poles", "integrators", "nominal_case"}
_PARAM_KEYS = {"nominal", "min", "max"}
_TEMPLATE_KEYS = {"method", "points", "seed"}
_FREQ_KEYS = {"design", "check"}
_CHECK_KEYS = {"min", "max", "points"}
_VERIFY_KEYS = {"points", "random", "seed", "tolerance_db"}
_SPEC_KEYS = {
    "stability": {"type", "bound", "band", "name"},
    "tracking": {"type", "upper", "lower", "step", "band", "name"},
    "output_disturbance": {"type", "bound", "band", "name"},
    "input_disturbance": {"type", "bound", "band", "name"},
    "control_effort": {"type", "bound", "band", "name"},
    "margins": {"type", "gain_margin_db", "phase_margin_deg", "band", "name"},
    "general": {"type", "A", "B", "C", "D", "bound", "band", "name"},
}
_SPEC_REQUIRED = {
    "stability": ("bound",),
    "tracking": (),  # upper and lower, or step: checked in specs()
    "output_disturbance": ("bound",),
    "input_disturbance": ("bound",),
    "control_effort": ("bound",),
    "margins": (),
    "general": ("A", "B", "C", "D", "bound"),
}
_STEP_KEYS = {"overshoot", "settling_time", "rise_time", "settling_band"}
_CONTROLLER_KEYS = {"integrators", "real_zeros", "real_poles", "complex_zeros",
                    "complex_poles", "sign", "max_order", "root_range", "fixed"}
_PREFILTER_KEYS = {"real_zeros", "real_poles", "complex_zeros", "complex_poles"}
_HAND_KEYS = {"name", "controller", "prefilter", "discretize"}
_TF_COEFF_KEYS = {"num", "den"}
_TF_ZPK_KEYS = {"gain", "zeros", "poles"}

# TOML integers are 64-bit (TOML 1.0, "Integer"); tomllib accepts any length.
_INT64 = (-(2 ** 63), 2 ** 63 - 1)
# Frequencies [rad/s] outside this range are a unit mistake, and the default
# check grid (a decade beyond the design frequencies) must stay finite and > 0.
_OMEGA_RANGE = (1e-12, 1e12)
# Most parameter samples one sample set (templates, verification grid, random
# verification samples, vertices) may have; the loader evaluates every set.
_MAX_SAMPLES = 250_000


def load_spec(path: str | os.PathLike[str]) -> Problem | MultiLoopProblem:
    """Read and validate a spec file.

    Parameters
    ----------
    path : str or PathLike
        A TOML file in the format of CONTRACT §1 (or §8: a multi-loop problem,
        read by :mod:`qftsynth.io.multispec`).

    Returns
    -------
    Problem, or MultiLoopProblem for a plant matrix or a cascade

    Raises
    ------
    SpecError
        Unreadable file, malformed TOML, or any invalid content; the message
        names the file, table and key.
    """
    file = str(path)
    try:
        raw = Path(path).read_bytes()
    except OSError as exc:
        raise SpecError(f"cannot read spec file ({exc.strerror or exc})", file=file) from None
    try:
        text = raw.decode("utf-8")
    except UnicodeDecodeError:
        raise SpecError("spec file is not UTF-8 text", file=file) from None
    return loads_spec(text, file=file)


def loads_spec(text: str, *, file: str = "<string>") -> Problem | MultiLoopProblem:
    """Like :func:`load_spec` for TOML given as a string."""
    try:
        data = tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise SpecError(f"malformed TOML: {exc}", file=file) from None
    except (RecursionError, MemoryError):
        raise SpecError("malformed TOML: nested too deeply", file=file) from None
    try:
        _check_integers(data, None, None)
        # Every number is checked for finiteness explicitly; numpy's overflow
        # warnings would only add noise around the one error message.
        with np.errstate(all="ignore"):
            loader = _Loader(file)
            if is_multiloop(data):  # CONTRACT §8, read with this loader's checks
                return multiloop_problem(loader, data)
            return loader.problem(data)
    except SpecError as exc:
        raise exc.located(file=file) from None
    except RecursionError:
        raise SpecError("spec nested too deeply", file=file) from None


def _check_integers(value: Any, table: str | None, key: str | None) -> None:
    """Reject integers that TOML does not allow (beyond 64 bits): no float holds them."""
    if isinstance(value, bool):
        return
    if isinstance(value, int):
        if not _INT64[0] <= value <= _INT64[1]:
            raise SpecError("integer out of the 64-bit range of TOML; write a float "
                            "such as 1e30 if that is really meant", table=table, key=key)
    elif isinstance(value, Mapping):
        inner = key if table is None else (f"{table}.{key}" if key is not None else table)
        for k, v in value.items():
            _check_integers(v, inner, k)
    elif isinstance(value, list):
        for i, v in enumerate(value):
            if isinstance(v, Mapping):
                _check_integers(v, entry_table(key if table is None else f"{table}.{key}", i),
                                None)
            else:
                _check_integers(v, table, key)


def entry_table(array: str, index: int) -> str:
    """The location of entry ``index`` (zero-based) of an array of tables as the user
    counts it: ``[[specs]] #3`` for the third ``[[specs]]`` table of the file."""
    return f"[[{array}]] #{index + 1}"


def _nearest(word: str, options: set[str] | list[str]) -> str | None:
    m = difflib.get_close_matches(word, sorted(options), n=1, cutoff=0.5)
    return m[0] if m else None


class _Loader:
    def __init__(self, file: str) -> None:
        self.file = file

    # -- generic checks ---------------------------------------------------
    def err(self, message: str, table: str | None = None, key: str | None = None) -> SpecError:
        return SpecError(message, file=self.file, table=table, key=key)

    def table(self, value: Any, table: str, allowed: set[str], required: tuple[str, ...] = ()
              ) -> Mapping[str, Any]:
        if not isinstance(value, Mapping):
            raise self.err(f"must be a table, got {_kind(value)}", table)
        for key in value:
            if key not in allowed:
                hint = _nearest(key, allowed)
                extra = f"; did you mean '{hint}'?" if hint else ""
                raise self.err(f"unknown key{extra} (valid keys: {', '.join(sorted(allowed))})",
                               table, key)
        for key in required:
            if key not in value:
                raise self.err("missing required key", table, key)
        return value

    def number(self, value: Any, table: str, key: str, *, positive: bool = False,
               integer: bool = False, minimum: float | None = None) -> float:
        if isinstance(value, bool) or not isinstance(value, int | float):
            raise self.err(f"expected a number, got {_kind(value)}", table, key)
        if integer and not isinstance(value, int):
            raise self.err(f"expected an integer, got {value!r}", table, key)
        if not math.isfinite(value):
            raise self.err(f"must be finite, got {value}", table, key)
        if positive and value <= 0:
            raise self.err(f"must be > 0, got {value}", table, key)
        if minimum is not None and value < minimum:
            raise self.err(f"must be >= {minimum:g}, got {value}", table, key)
        return value

    def string(self, value: Any, table: str | None, key: str) -> str:
        if not isinstance(value, str):
            raise self.err(f"expected a string, got {_kind(value)}", table, key)
        return value

    # (the wording of this loader's messages, for the multi-loop loader it drives)
    @staticmethod
    def kind(value: Any) -> str:
        return _kind(value)

    @staticmethod
    def nearest(word: str, options: set[str] | list[str]) -> str | None:
        return _nearest(word, options)

    @staticmethod
    def entry(array: str, index: int) -> str:
        return entry_table(array, index)

    # -- the file ---------------------------------------------------------
    def problem(self, data: Mapping[str, Any]) -> Problem:
        self.table(data, None, _TOP_KEYS, ("name", "plant", "frequencies", "specs"))
        name = self.string(data["name"], None, "name").strip()
        if not name:
            raise self.err("must not be empty", None, "name")
        if any(c in name for c in "/\\\0") or name in (".", ".."):
            raise self.err("must be a short id without path separators", None, "name")
        description = self.string(data.get("description", ""), None, "description")
        measured = None
        if isinstance(data["plant"], Mapping) and "data" in data["plant"]:
            plant = measured = self.measured_plant(data["plant"])  # CONTRACT §7 data form
            self.measured_only(data)
        else:
            parameters = self.parameters(data["plant"])
            plant = self.plant(data["plant"], parameters)
        sampling = self.sampling(data.get("templates", {}))
        design, check = self.frequencies(data["frequencies"], measured)
        verification = self.verification(data.get("verification", {}))
        specs = self.specs(data["specs"], plant)
        controller = self.controller(data.get("controller", {}))
        has_tracking = any(s.kind == "tracking" for s in specs)
        prefilter = None
        if "prefilter" in data:
            prefilter = self.prefilter(data["prefilter"])
        elif has_tracking:
            prefilter = PrefilterStructure(given=False)
        digital = None
        if "sampling" in data:
            digital = self.digital(data["sampling"])
            if isinstance(plant, StateSpacePlant):
                # the sampled-data path (qftsynth.model.sampled, digital, wplane) works on
                # z-domain polynomials; a state-space plant must not be turned into them
                raise self.err("a state-space plant cannot be sampled yet: a [sampling] "
                               "problem needs the plant as num/den (its exact ZOH "
                               "equivalent is formed from the coefficients); drop [sampling] "
                               "or give num and den", "plant", "A")
        if digital is not None and controller.fixed is not None:
            raise self.err("fixed controller elements are not supported for sampled-data "
                           "problems ([sampling]) yet: leave 'fixed' out, or design the loop "
                           "in continuous time (without [sampling])", "controller", "fixed")
        hands = self.hand_designs(data.get("hand_designs", []), digital)
        if isinstance(plant, StateSpacePlant):
            for i, hand in enumerate(hands):
                if not hand.controller.is_proper:
                    raise self.err("an improper controller (more zeros than poles) cannot "
                                   "be checked with a state-space plant: the loop is closed "
                                   "in state space; add a filter pole per extra zero",
                                   entry_table("hand_designs", i), "controller")
        try:
            problem = Problem(name=name, plant=plant, specs=tuple(specs), design_omega=design,
                              check_omega=check, sampling=sampling, verification=verification,
                              controller=controller,
                              prefilter=prefilter if has_tracking else None,
                              hand_designs=tuple(hands), description=description,
                              source=self.file, digital=digital)
        except SpecError as exc:
            raise exc.located(file=self.file) from None
        self.validate_plant(problem)
        if controller.fixed is not None and measured is not None:
            from ..synthesis.fixed import absorbed_plant

            try:  # the measured responses times the fixed part must be data too
                absorbed_plant(problem.plant, controller.fixed)
            except SpecError as exc:
                raise exc.located(file=self.file, table="controller", key="fixed") from None
        return problem

    def parameters(self, plant: Any) -> list[Parameter]:
        plant = self.table(plant, "plant", _PLANT_KEYS)
        self.plant_form(plant)
        raw = plant.get("parameters", {})
        if not isinstance(raw, Mapping):
            raise self.err(f"must be a table, got {_kind(raw)}", "plant", "parameters")
        out = []
        for key, value in raw.items():
            where = f"plant.parameters.{key}"
            if not key.isidentifier() or key.startswith("_"):
                raise self.err("parameter names must be identifiers (letters, digits, _)",
                               "plant.parameters", key)
            if isinstance(value, Mapping):
                self.table(value, where, _PARAM_KEYS, ("min", "max"))
                lo = self.number(value["min"], where, "min")
                hi = self.number(value["max"], where, "max")
                if lo > hi:
                    raise self.err(f"min {lo:g} > max {hi:g}", where, "min")
                nominal = value.get("nominal")
                if nominal is not None:
                    nominal = self.number(nominal, where, "nominal")
                    if not lo <= nominal <= hi:
                        raise self.err(f"nominal {nominal:g} outside [min, max] = "
                                       f"[{lo:g}, {hi:g}]", where, "nominal")
                out.append(Parameter(key, lo, hi, nominal))
            else:
                if isinstance(value, bool) or not isinstance(value, int | float):
                    raise self.err(f"expected a number (a fixed constant) or a table "
                                   f"{{nominal, min, max}}, got {_kind(value)}",
                                   "plant.parameters", key)
                v = self.number(value, "plant.parameters", key)
                out.append(Parameter.fixed(key, v))
        return out

    def plant_form(self, plant: Mapping[str, Any]) -> str:
        """Which of :data:`_PLANT_FORMS` the [plant] table is written in: the keys of
        one form only, all its required keys present."""
        given = [(form, [k for k in (*req, *opt) if k in plant])
                 for form, (req, opt) in _PLANT_FORMS.items()]
        given = [(form, keys) for form, keys in given if keys]
        if len(given) > 1:
            (first, keys1), (second, keys2) = given[:2]
            raise self.err(f"the plant is given both in {first} form ({', '.join(keys1)}) "
                           f"and in {second} form ({', '.join(keys2)}); keep one form",
                           "plant", keys2[0])
        form = given[0][0] if given else "transfer-function"
        required, optional = _PLANT_FORMS[form]
        for key in required:
            if key not in plant:
                extra = f" (the {form} form needs {', '.join(required)}"
                extra += f"; {', '.join(optional)} optional)" if optional else ")"
                raise self.err("missing required key" + extra, "plant", key)
        return form

    def plant(self, plant: Mapping[str, Any], parameters: list[Parameter]) -> PlantFamily:
        self.lets(plant)
        delay = plant.get("delay", 0.0)
        if isinstance(delay, bool) or not isinstance(delay, int | float | str):
            raise self.err(f"expected a number or an expression string, got {_kind(delay)}",
                           "plant", "delay")
        if isinstance(delay, int | float):
            self.number(delay, "plant", "delay", minimum=0.0)
        build = {"transfer-function": self.plant_tf,
                 "state-space": self.plant_ss}[self.plant_form(plant)]
        try:
            return build(plant, parameters, delay)
        except SpecError as exc:
            raise exc.located(file=self.file, table="plant") from None

    def plant_ss(self, plant: Mapping[str, Any], parameters: list[Parameter], delay: Any
                 ) -> StateSpacePlant:
        # shapes and entries are checked (with the key named) by StateSpacePlant
        return StateSpacePlant(plant["A"], plant["B"], plant["C"], plant.get("D"), parameters,
                               let=dict(plant.get("let", {})), delay=delay)

    def lets(self, plant: Mapping[str, Any]) -> None:
        let = plant.get("let", {})
        if not isinstance(let, Mapping):
            raise self.err(f"must be a table, got {_kind(let)}", "plant", "let")
        for key, value in let.items():
            if not key.isidentifier() or key.startswith("_"):
                raise self.err("let names must be identifiers", "plant.let", key)
            if isinstance(value, bool) or not isinstance(value, int | float | str):
                raise self.err(f"expected a number or an expression string, got {_kind(value)}",
                               "plant.let", key)
            if isinstance(value, float) and not math.isfinite(value):
                raise self.err(f"must be finite, got {value}", "plant.let", key)

    def plant_tf(self, plant: Mapping[str, Any], parameters: list[Parameter], delay: Any
                 ) -> ExpressionPlant:
        coeffs = {}
        for key in ("num", "den"):
            value = plant[key]
            if not isinstance(value, list) or not value:
                raise self.err("expected a non-empty list of coefficients (descending powers "
                               "of s)", "plant", key)
            for i, c in enumerate(value):
                if isinstance(c, bool) or not isinstance(c, int | float | str):
                    raise self.err(f"coefficient {i} must be a number or an expression "
                                   f"string, got {_kind(c)}", "plant", key)
                if isinstance(c, float) and not math.isfinite(c):
                    raise self.err(f"coefficient {i} must be finite, got {c}", "plant", key)
            coeffs[key] = value
        return ExpressionPlant(coeffs["num"], coeffs["den"], parameters,
                               let=dict(plant.get("let", {})), delay=delay)

    def sampling(self, value: Any) -> Sampling:
        t = self.table(value, "templates", _TEMPLATE_KEYS)
        method = self.string(t.get("method", "grid"), "templates", "method")
        if method not in ("grid", "vertices", "edges", "random"):
            hint = _nearest(method, ["grid", "vertices", "edges", "random"])
            extra = f"; did you mean '{hint}'?" if hint else ""
            raise self.err(f"unknown method '{method}'{extra} (use grid, vertices, edges "
                           "or random)", "templates", "method")
        points = t.get("points")
        if points is not None:
            points = int(self.number(points, "templates", "points", integer=True, minimum=1))
            if method in ("grid", "edges") and points < 2:
                raise self.err("grid and edges sampling need at least 2 points",
                               "templates", "points")
            if method == "grid" and points > 1000:
                raise self.err("more than 1000 points per parameter is not sensible",
                               "templates", "points")
        seed = int(self.number(t.get("seed", 0), "templates", "seed", integer=True, minimum=0))
        return Sampling(method, points, seed)

    def verification(self, value: Any) -> VerificationSampling:
        t = self.table(value, "verification", _VERIFY_KEYS)
        points = t.get("points")
        if points is not None:
            points = int(self.number(points, "verification", "points", integer=True,
                                     minimum=2))
        random = int(self.number(t.get("random", 2000), "verification", "random",
                                 integer=True, minimum=0))
        seed = int(self.number(t.get("seed", 12345), "verification", "seed", integer=True,
                               minimum=0))
        tol = float(self.number(t.get("tolerance_db", 1e-3), "verification", "tolerance_db",
                                minimum=0.0))
        if tol > 0.1:
            raise self.err(f"tolerance_db {tol:g} dB is too loose (at most 0.1 dB)",
                           "verification", "tolerance_db")
        return VerificationSampling(points=points, random=random, seed=seed, tolerance_db=tol)

    def frequencies(self, value: Any, measured: MeasuredPlant | None = None
                    ) -> tuple[np.ndarray, np.ndarray | None]:
        if measured is not None:
            return self.measured_frequencies(value, measured)
        t = self.table(value, "frequencies", _FREQ_KEYS, ("design",))
        design = t["design"]
        if not isinstance(design, list) or not design:
            raise self.err("expected a non-empty list of frequencies [rad/s]",
                           "frequencies", "design")
        for i, w in enumerate(design):
            if isinstance(w, bool) or not isinstance(w, int | float) or \
                    not math.isfinite(w) or w <= 0:
                raise self.err(f"entry {i} must be a finite number > 0 rad/s, got {w!r}",
                               "frequencies", "design")
            self.omega_in_range(w, "frequencies", "design")
        check = None
        if "check" in t:
            c = self.table(t["check"], "frequencies.check", _CHECK_KEYS, ("min", "max"))
            lo = self.number(c["min"], "frequencies.check", "min", positive=True)
            hi = self.number(c["max"], "frequencies.check", "max", positive=True)
            if lo >= hi:
                raise self.err(f"min {lo:g} >= max {hi:g}", "frequencies.check", "min")
            self.omega_in_range(lo, "frequencies.check", "min")
            self.omega_in_range(hi, "frequencies.check", "max")
            n = int(self.number(c.get("points", 2000), "frequencies.check", "points",
                                integer=True, minimum=2))
            if n > 200000:
                raise self.err("more than 200,000 check points is not sensible",
                               "frequencies.check", "points")
            check = np.logspace(math.log10(lo), math.log10(hi), n)
            check = np.union1d(check, np.asarray(design, dtype=float))
        return np.asarray(design, dtype=float), check

    # -- a measured plant (CONTRACT §7: [plant] data = "file.csv") -------------
    def measured_plant(self, plant: Mapping[str, Any]) -> MeasuredPlant:
        mixed = sorted(set(plant) & _PLANT_KEYS)
        if mixed:
            raise self.err(f"a data plant takes no '{mixed[0]}': the measured responses are "
                           "the plant (a [plant] table is either num/den or data)", "plant",
                           mixed[0])
        self.table(plant, "plant", _MEASURED_KEYS, ("data", "unstable_poles"))
        path = self.string(plant["data"], "plant", "data")
        if not path.strip():
            raise self.err("must name a CSV file", "plant", "data")
        counts = {}
        for key in ("unstable_poles", "integrators"):
            v = plant.get(key, 0)
            if isinstance(v, bool) or not isinstance(v, int) or v < 0:
                raise self.err(f"must be a whole number >= 0, got {_kind(v)}", "plant", key)
            if v > 64:
                raise self.err(f"{v} poles is not a plant (at most 64)", "plant", key)
            counts[key] = v
        nominal = plant.get("nominal_case")
        if nominal is not None:
            if isinstance(nominal, bool) or not isinstance(nominal, str | int):
                raise self.err(f"expected a case label (string or integer), got "
                               f"{_kind(nominal)}", "plant", "nominal_case")
            nominal = str(nominal)
        base = Path(self.file).parent if self.file and self.file != "<string>" else Path(".")
        csv_path = Path(path) if Path(path).is_absolute() else base / path
        try:
            data = read_frd_csv(csv_path)
            return MeasuredPlant(data, nominal_case=nominal, **counts)
        except SpecError as exc:
            raise exc.located(file=self.file, table="plant",
                              key=exc.key or "data") from None

    def measured_only(self, data: Mapping[str, Any]) -> None:
        """Tables that mean nothing for a measured family are bad input, not ignored."""
        if "templates" in data:
            raise self.err("a data plant's templates are its measured cases; remove "
                           "[templates]", "templates")
        ver = data.get("verification", {})
        if isinstance(ver, Mapping):
            for key in ("points", "random", "seed"):
                if key in ver:
                    raise self.err("a data plant is verified on its measured cases (no "
                                   "parameter samples); only tolerance_db applies",
                                   "verification", key)
        if "sampling" in data:
            raise self.err("a measured plant cannot drive a sampled-data loop (its ZOH "
                           "equivalent needs a model); remove [sampling]", "sampling")

    def measured_frequencies(self, value: Any, plant: MeasuredPlant
                             ) -> tuple[np.ndarray, np.ndarray]:
        """``design`` optional (default: measured frequencies, 3 per decade); every
        frequency within the data's range; the check grid is the measured
        frequencies within ``check = {min, max}`` (no ``points``)."""
        t = self.table(value, "frequencies", _FREQ_KEYS)
        w = plant.omega
        lo_w, hi_w = float(w[0]), float(w[-1])
        if "design" in t:
            design = t["design"]
            if not isinstance(design, list) or not design:
                raise self.err("expected a non-empty list of frequencies [rad/s]",
                               "frequencies", "design")
            for i, x in enumerate(design):
                if isinstance(x, bool) or not isinstance(x, int | float) or \
                        not math.isfinite(x) or x <= 0:
                    raise self.err(f"entry {i} must be a finite number > 0 rad/s, got {x!r}",
                                   "frequencies", "design")
                self.within_data(x, plant, "frequencies", "design")
            design = np.asarray(design, dtype=float)
        else:
            design = measured_design_frequencies(w)
        check = w
        if "check" in t:
            c = self.table(t["check"], "frequencies.check", _CHECK_KEYS, ("min", "max"))
            if "points" in c:
                raise self.err("a data plant is checked at its measured frequencies; give "
                               "only min and max", "frequencies.check", "points")
            lo = self.number(c["min"], "frequencies.check", "min", positive=True)
            hi = self.number(c["max"], "frequencies.check", "max", positive=True)
            if lo >= hi:
                raise self.err(f"min {lo:g} >= max {hi:g}", "frequencies.check", "min")
            self.within_data(lo, plant, "frequencies.check", "min")
            self.within_data(hi, plant, "frequencies.check", "max")
            check = w[(w >= lo * (1 - 1e-12)) & (w <= hi * (1 + 1e-12))]
            if check.size == 0:
                raise self.err(f"no measured frequency lies in [{lo:g}, {hi:g}] rad/s "
                               f"(measured: {lo_w:g} … {hi_w:g})", "frequencies.check", "min")
        return design, check

    def within_data(self, w: float, plant: MeasuredPlant, table: str, key: str) -> None:
        lo, hi = float(plant.omega[0]), float(plant.omega[-1])
        if not lo * (1 - 1e-12) <= w <= hi * (1 + 1e-12):
            raise self.err(f"frequency {w:g} rad/s is outside the measured data's range "
                           f"[{lo:g}, {hi:g}] rad/s (nothing is known there)", table, key)

    def omega_in_range(self, w: float, table: str, key: str) -> None:
        lo, hi = _OMEGA_RANGE
        if not lo <= w <= hi:
            raise self.err(f"frequency {w:g} rad/s is outside [{lo:g}, {hi:g}] rad/s "
                           "(frequencies are in rad/s)", table, key)

    def specs(self, value: Any, plant: ExpressionPlant | None = None) -> list[Spec]:
        if not isinstance(value, list) or not value:
            raise self.err("expected at least one [[specs]] table", None, "specs")
        out = []
        for i, item in enumerate(value):
            where = entry_table("specs", i)
            if not isinstance(item, Mapping):
                raise self.err(f"must be a table, got {_kind(item)}", where)
            if "type" not in item:
                raise self.err("missing required key", where, "type")
            kind = item["type"]
            if not isinstance(kind, str) or kind not in SPEC_TYPES:
                hint = _nearest(str(kind), list(SPEC_TYPES))
                extra = f"; did you mean '{hint}'?" if hint else ""
                raise self.err(f"unknown spec type {kind!r}{extra} (use "
                               f"{', '.join(SPEC_TYPES)})", where, "type")
            where = f"{entry_table('specs', i)} ({kind})"
            self.table(item, where, _SPEC_KEYS[kind], _SPEC_REQUIRED[kind])
            band = (0.0, math.inf)
            if "band" in item:
                band = self.band(item["band"], where)
            name = self.string(item.get("name", kind), where, "name") if "name" in item else ""
            if kind in ("margins", "general"):
                out.append(self.general_spec(kind, item, where, band, name, plant))
                continue
            step = None
            if kind == "tracking" and "step" in item:
                for key in ("upper", "lower"):
                    if key in item:
                        raise self.err("give either 'step' (targets the tool turns into "
                                       "bounds) or 'upper' and 'lower', not both", where, key)
                step = self.step_targets(item["step"], where)
                models = self.tracking_models(step, where)
                args = (models.upper, models.lower)
            elif kind == "tracking":
                for key in ("upper", "lower"):
                    if key not in item:
                        raise self.err("missing required key (or give 'step' targets "
                                       "instead of 'upper' and 'lower')", where, key)
                upper = self.tf(item["upper"], where, "upper")
                lower = self.tf(item["lower"], where, "lower")
                args = (upper, lower)
            else:
                args = (self.tf(item["bound"], where, "bound"), None)
            for w, label in zip(args, ("upper", "lower") if kind == "tracking"
                                else ("bound",), strict=False):
                if w is not None and not w.is_proper and not math.isfinite(band[1]):
                    raise self.err("weight is improper (more zeros than poles) and the band "
                                   "is unbounded; give the spec a finite 'band' or use a "
                                   "proper weight", where, label)
            try:
                out.append(Spec(kind, args[0], args[1], band, name, step=step))
            except SpecError as exc:
                key = "bound" if kind != "tracking" else None
                if "band" in exc.message:
                    key = "band"
                raise exc.located(file=self.file, table=where, key=key) from None
            if kind == "tracking":
                self.check_tracking_order(out[-1], where)
        return out

    def step_targets(self, value: Any, where: str) -> StepTargets:
        table = f"{where}.step"
        self.table(value, table, _STEP_KEYS, ("overshoot", "settling_time"))
        args = {}
        for key in sorted(_STEP_KEYS):
            if key in value:
                args[key] = self.number(value[key], table, key)
        try:
            return StepTargets(**args)
        except SpecError as exc:
            raise exc.located(file=self.file, table=table, key=exc.key) from None

    def tracking_models(self, step: StepTargets, where: str) -> TrackingModels:
        try:
            return derive_tracking_models(step)
        except SpecError as exc:
            raise exc.located(file=self.file, table=f"{where}.step", key=exc.key) from None

    def general_spec(self, kind: str, item: Mapping[str, Any], where: str,
                     band: tuple[float, float], name: str,
                     plant: ExpressionPlant | None) -> Spec:
        """A margins or general spec (its keys already checked against the table)."""
        if kind == "margins":
            if "gain_margin_db" not in item and "phase_margin_deg" not in item:
                raise self.err("a margins spec needs gain_margin_db, phase_margin_deg or "
                               "both", where, "gain_margin_db")
            margins = {}
            for key, unit in (("gain_margin_db", "dB"), ("phase_margin_deg", "degrees")):
                if key in item:
                    v = item[key]
                    if isinstance(v, bool) or not isinstance(v, int | float):
                        raise self.err(f"expected a number of {unit}, got {_kind(v)}", where,
                                       key)
                    margins[key] = float(v)
            try:
                return Spec("margins", ZPK.constant(1.0), band=band, name=name, **margins)
            except SpecError as exc:
                raise exc.located(file=self.file, table=where) from None
        terms = {key: self.family_tf(item[key], where, key) for key in TERM_KEYS}
        bound = self.tf(item["bound"], where, "bound")
        if not bound.is_proper and not math.isfinite(band[1]):
            raise self.err("weight is improper (more zeros than poles) and the band is "
                           "unbounded; give the spec a finite 'band' or use a proper weight",
                           where, "bound")
        try:
            general = GeneralTerms(**terms)
        except SpecError as exc:
            raise exc.located(file=self.file, table=where,
                              key="D" if "C + D" in exc.message else "B") from None
        if plant is not None:
            try:
                general = general.bind(known_names(plant))
            except SpecError as exc:
                raise exc.located(file=self.file, table=where) from None
        try:
            return Spec("general", bound, band=band, name=name, terms=general)
        except SpecError as exc:
            raise exc.located(file=self.file, table=where, key="bound") from None

    def family_tf(self, value: Any, where: str, key: str) -> FamilyTF:
        """A general spec's term: a number or expression, {num, den} of numbers or
        expressions, or {gain, zeros, poles} with a number or expression gain."""
        if isinstance(value, bool):
            raise self.err("expected a number, an expression string or a transfer function "
                           "table, got a boolean", where, key)
        if isinstance(value, int | float):
            if not math.isfinite(value):
                raise self.err(f"must be finite, got {value}", where, key)
            return FamilyTF(gain=float(value))
        if isinstance(value, str):
            return FamilyTF(gain=value)
        if not isinstance(value, Mapping):
            raise self.err(f"expected a number, an expression, {{num, den}} or {{gain, zeros, "
                           f"poles}}, got {_kind(value)}", where, key)
        keys = set(value)
        if keys & _TF_ZPK_KEYS and not keys & _TF_COEFF_KEYS:
            gain = value.get("gain")
            rest = {k: v for k, v in value.items() if k != "gain"}
            base = self.tf({"gain": 1, **rest}, where, key)
            if gain is None:
                raise self.err("zpk transfer function is missing 'gain'", where, key)
            if isinstance(gain, bool) or not isinstance(gain, int | float | str):
                raise self.err(f"gain: expected a number or an expression string, got "
                               f"{_kind(gain)}", where, key)
            return FamilyTF(gain=gain, base=base)
        if keys & _TF_ZPK_KEYS:
            raise self.err("mixes {num, den} and {gain, zeros, poles} forms", where, key)
        for k in keys - _TF_COEFF_KEYS:
            hint = _nearest(k, _TF_COEFF_KEYS | _TF_ZPK_KEYS)
            raise self.err(f"unknown transfer function key '{k}'"
                           + (f"; did you mean '{hint}'?" if hint else ""), where, key)
        coeffs = {}
        for k in ("num", "den"):
            if k not in value:
                raise self.err(f"transfer function is missing '{k}'", where, key)
            lst = value[k]
            if not isinstance(lst, list) or not lst:
                raise self.err(f"'{k}' must be a non-empty list of coefficients (numbers or "
                               "expression strings)", where, key)
            if len(lst) > 64:
                raise self.err(f"'{k}' has more than 64 coefficients", where, key)
            for i, c in enumerate(lst):
                if isinstance(c, bool) or not isinstance(c, int | float | str):
                    raise self.err(f"{k}[{i}]: expected a number or an expression string, "
                                   f"got {_kind(c)}", where, key)
                if isinstance(c, float) and not math.isfinite(c):
                    raise self.err(f"{k}[{i}]: must be finite, got {c}", where, key)
            coeffs[k] = tuple(lst)
        if all(isinstance(c, int | float) and c == 0 for c in coeffs["den"]):
            raise self.err("denominator is identically zero", where, key)
        return FamilyTF(num=coeffs["num"], den=coeffs["den"])

    def check_tracking_order(self, spec: Spec, where: str) -> None:
        # Only obvious inversions are rejected here; the bounds stage reports
        # per-frequency infeasibility (upper < lower somewhere) precisely.
        w = np.logspace(-3, 3, 61)
        up, lo = spec.upper_mag(w), spec.lower_mag(w)
        if np.all(up < lo):
            raise self.err("upper bound lies below the lower bound at every frequency "
                           "(swapped upper and lower?)", where, "upper")

    def band(self, value: Any, where: str) -> tuple[float, float]:
        if not isinstance(value, list) or len(value) != 2:
            raise self.err("expected [lo, hi] in rad/s", where, "band")
        lo, hi = value
        for v in (lo, hi):
            if isinstance(v, bool) or not isinstance(v, int | float) or math.isnan(v):
                raise self.err(f"band entries must be numbers, got {v!r}", where, "band")
        if lo < 0:
            raise self.err(f"band lower end {lo:g} < 0", where, "band")
        if lo >= hi:
            raise self.err(f"band [{lo:g}, {hi:g}] needs lo < hi", where, "band")
        return float(lo), float(hi)

    def tf(self, value: Any, where: str, key: str) -> ZPK:
        try:
            return parse_tf(value)
        except SpecError as exc:
            raise SpecError(exc.message, file=self.file, table=where, key=key) from None

    def controller(self, value: Any) -> ControllerStructure:
        t = self.table(value, "controller", _CONTROLLER_KEYS)
        kwargs: dict[str, Any] = {}
        for key in ("integrators", "real_zeros", "real_poles", "complex_zeros",
                    "complex_poles", "max_order"):
            if key in t:
                kwargs[key] = int(self.number(t[key], "controller", key, integer=True,
                                              minimum=0))
                if kwargs[key] > 12:
                    raise self.err(f"{kwargs[key]} is more than the 12 allowed (a controller "
                                   "of that order is not a sensible QFT design)", "controller",
                                   key)
        if "sign" in t:
            sign = t["sign"]
            if sign not in ("auto", 1, -1) or isinstance(sign, bool):
                raise self.err(f"must be \"auto\", 1 or -1, got {sign!r}", "controller", "sign")
            kwargs["sign"] = sign
        if "root_range" in t:
            rr = t["root_range"]
            if not isinstance(rr, list) or len(rr) != 2:
                got = (f"{len(rr)} entr{'y' if len(rr) == 1 else 'ies'}" if isinstance(rr, list)
                       else _kind(rr))
                raise self.err(f"expected [lo, hi] in rad/s, got {got}", "controller",
                               "root_range")
            lo, hi = (self.number(v, "controller", "root_range", positive=True) for v in rr)
            if lo >= hi:
                raise self.err(f"root_range [{lo:g}, {hi:g}] needs lo < hi", "controller",
                               "root_range")
            kwargs["root_range"] = (float(lo), float(hi))
        if "fixed" in t:
            kwargs["fixed"] = self.fixed_part(t["fixed"])
        try:
            return ControllerStructure(**kwargs)
        except SpecError as exc:
            raise exc.located(file=self.file) from None

    def fixed_part(self, value: Any) -> ZPK:
        """``[controller] fixed``: a transfer function (CONTRACT §1 forms) or a list of
        them, multiplied; proper and not zero (checked by ControllerStructure)."""
        items = value if isinstance(value, list) else [value]
        if not items:
            raise self.err("an empty list: give a transfer function ({num, den} or {gain, "
                           "zeros, poles}) or a list of them, or leave 'fixed' out",
                           "controller", "fixed")
        out = ZPK.constant(1.0)
        for i, item in enumerate(items):
            if isinstance(item, list):
                raise self.err("expected a transfer function ({num, den} or {gain, zeros, "
                               "poles}) or a list of them, got a list inside the list"
                               + (f" (entry #{i + 1})" if len(items) > 1 else ""),
                               "controller", "fixed")
            try:
                part = parse_tf(item)
            except SpecError as exc:
                where = f"fixed #{i + 1} of {len(items)}: " if isinstance(value, list) else ""
                raise self.err(where + exc.message, "controller", "fixed") from None
            out = zpk_product(out, part)
        if out.zeros.size + out.poles.size > 24:
            raise self.err(f"{out.zeros.size} zeros and {out.poles.size} poles: more than the "
                           "24 roots a fixed part may have", "controller", "fixed")
        return out

    def prefilter(self, value: Any) -> PrefilterStructure:
        t = self.table(value, "prefilter", _PREFILTER_KEYS)
        # Omitted counts are 0 (CONTRACT §1), also in an empty [prefilter] table;
        # only a missing table gets the default structure.
        kwargs: dict[str, int] = {"real_poles": 0}
        for key in _PREFILTER_KEYS:
            if key in t:
                kwargs[key] = int(self.number(t[key], "prefilter", key, integer=True,
                                              minimum=0))
        try:
            return PrefilterStructure(**kwargs)
        except SpecError as exc:
            raise exc.located(file=self.file) from None

    def digital(self, value: Any) -> DigitalLoop:
        value = self.table(value, "sampling", _SAMPLING_KEYS, ("period",))
        period = self.number(value["period"], "sampling", "period", positive=True)
        delay = value.get("computation_delay", 0)
        if isinstance(delay, bool) or not isinstance(delay, int) or delay < 0:
            raise self.err(f"must be a whole number of periods >= 0, got {delay!r}",
                           "sampling", "computation_delay")
        aa = None
        if "anti_aliasing" in value:
            aa = self.tf(value["anti_aliasing"], "sampling", "anti_aliasing")
        try:
            return DigitalLoop(period, delay, aa)
        except SpecError as exc:
            raise exc.located(file=self.file) from None

    def hand_designs(self, value: Any, digital: DigitalLoop | None = None
                     ) -> list[HandDesign]:
        if not isinstance(value, list):
            raise self.err("expected [[hand_designs]] tables", None, "hand_designs")
        out: list[HandDesign] = []
        for i, item in enumerate(value):
            where = entry_table("hand_designs", i)
            self.table(item, where, _HAND_KEYS, ("name", "controller"))
            name = self.string(item["name"], where, "name")
            if any(h.name == name for h in out):
                raise self.err(f"duplicate hand design name '{name}'", where, "name")
            g = self.tf(item["controller"], where, "controller")
            # An improper hand controller (a textbook PID) is accepted: its loop
            # with a strictly proper plant is proper; verify reports its effort.
            f = None
            if "prefilter" in item:
                f = self.tf(item["prefilter"], where, "prefilter")
                if not f.is_proper:
                    raise self.err("prefilter is improper (more zeros than poles)", where,
                                   "prefilter")
            method = None
            if "discretize" in item:
                method = self.string(item["discretize"], where, "discretize")
                if digital is None:
                    raise self.err("'discretize' needs a [sampling] table (the period)",
                                   where, "discretize")
                if method not in _DISCRETIZE:
                    near = _nearest(method, list(_DISCRETIZE))
                    extra = f" (did you mean '{near}'?)" if near else ""
                    raise self.err(f"unknown method {method!r}{extra}; use tustin, zoh or "
                                   "matched", where, "discretize")
                if not g.is_proper:
                    raise self.err("an improper controller cannot be discretized (more zeros "
                                   "than poles)", where, "controller")
                g = discretize(g, digital.period, method)
                f = None if f is None else discretize(f, digital.period, method)
            elif digital is not None and not g.is_proper:
                raise self.err("a digital controller G(z) must be causal (no more zeros than "
                               "poles)", where, "controller")
            out.append(HandDesign(name, g, f, discretize=method))
        return out

    def validate_plant(self, problem: Problem) -> None:
        plant = problem.plant
        if plant.cases() is not None:  # a measured family: read and checked already
            return
        n_unc = len(plant.uncertain)
        pts = problem.sampling.resolved_points(n_unc)
        ver = problem.verification
        k = ver.grid_points(n_unc, pts if problem.sampling.method == "grid" else None)
        self.check_sample_counts(problem, n_unc, pts, k)
        samples = [plant.nominal_values()[None, :],
                   sample_parameters(plant.parameters, problem.sampling.method, pts,
                                     problem.sampling.seed)]
        if n_unc:
            samples.append(sample_parameters(plant.parameters, "vertices"))
            samples.append(sample_parameters(plant.parameters, "grid", k))
            if ver.random:
                samples.append(sample_parameters(plant.parameters, "random", ver.random,
                                                 ver.seed))
        try:
            plant.validate(np.concatenate(samples))
        except SpecError as exc:
            raise exc.located(file=self.file) from None
        self.validate_general(problem, np.concatenate(samples))

    def validate_general(self, problem: Problem, values: np.ndarray) -> None:
        """Every general spec's A..D finite, with a nonzero denominator, at every sample
        the loader evaluates the plant at (at a few frequencies of the check range)."""
        w = np.geomspace(problem.check_omega.min(), problem.check_omega.max(), 7)
        for i, sp in enumerate(problem.specs):
            if sp.kind != "general":
                continue
            where = f"{entry_table('specs', i)} (general)"
            resp = np.ones((values.shape[0], w.size), complex)
            vals = sp.terms.at(problem.plant, values, w, resp)
            for key, v, tf in zip(TERM_KEYS, vals, sp.terms.terms(), strict=True):
                bad = np.argwhere(~np.isfinite(v))
                if bad.size and not tf.plant:
                    r = values[bad[0][0]]
                    row = ", ".join(f"{k}={x:.6g}" for k, x in zip(problem.plant.names, r,
                                                                    strict=True))
                    raise self.err(f"{key} is not finite at ω = {w[bad[0][1]]:g} rad/s for "
                                   f"({row}) (a zero denominator, or a division by zero "
                                   "in an expression?)", where, key)
            c, d = vals[2], vals[3]
            dead = np.flatnonzero(np.all(c == 0, axis=1) & np.all(d == 0, axis=1))
            if dead.size:
                row = ", ".join(f"{k}={x:.6g}" for k, x in zip(problem.plant.names,
                                                                values[dead[0]], strict=True))
                raise self.err(f"C + D·G is identically zero for ({row}): C and D vanish "
                               "there", where, "D")

    def check_sample_counts(self, problem: Problem, n_unc: int, pts: int | None,
                            k: int) -> None:
        # Counted before sampling: a huge request must be an error, not an
        # allocation of terabytes or a loader that never returns.
        if n_unc == 0:
            return
        limit = _MAX_SAMPLES
        vertices = 2 ** n_unc
        if vertices > limit:
            raise self.err(f"{n_unc} uncertain parameters give {vertices:,} vertices "
                           f"(more than {limit:,}); fix some parameters (min = max)",
                           "plant.parameters")
        method = problem.sampling.method
        n_design = {"grid": (pts or 0) ** n_unc, "vertices": vertices,
                    "edges": n_unc * 2 ** (n_unc - 1) * (pts or 0),
                    "random": pts or 0}[method]
        if n_design > limit:
            raise self.err(f"{method} sampling with {pts} points and {n_unc} uncertain "
                           f"parameters gives {n_design:,} plants (more than {limit:,}); "
                           "use fewer points", "templates", "points")
        ver = problem.verification
        if k ** n_unc > limit:
            raise self.err(f"a verification grid of {k} points per parameter with {n_unc} "
                           f"uncertain parameters has {k ** n_unc:,} plants (more than "
                           f"{limit:,}); use fewer points", "verification", "points")
        if ver.random > limit:
            raise self.err(f"{ver.random:,} random verification samples are more than "
                           f"{limit:,}", "verification", "random")


def measured_design_frequencies(omega: np.ndarray, per_decade: float = 3.0) -> np.ndarray:
    """Default design frequencies of a measured plant: the measured frequencies
    nearest to a log-spaced set of ``per_decade`` per decade over the data's range
    (both ends included), so that bounds are computed on data, not interpolations."""
    omega = np.asarray(omega, dtype=float)
    decades = math.log10(omega[-1] / omega[0])
    target = np.logspace(math.log10(omega[0]), math.log10(omega[-1]),
                         max(2, int(round(decades * per_decade)) + 1))
    idx = np.abs(np.log(omega)[None, :] - np.log(target)[:, None]).argmin(axis=1)
    return omega[np.unique(idx)]


def discretize(g: ZPK, period: float, method: str) -> ZPK:
    """A continuous G(s) as G(z) at ``period``: ``tustin`` (without prewarping) is
    the bilinear substitution s = (2/T)(z − 1)/(z + 1), done root by root
    (:func:`qftsynth.model.wplane.zpk_w_to_z`); ``zoh`` the exact ZOH equivalent
    (:func:`qftsynth.model.sampled.zoh_rows`); ``matched`` python-control's
    ``sample_system``. (python-control's Tustin goes through a state space, which
    warns of ill-conditioning for coefficients spread over many decades.)"""
    if method == "tustin":
        from ..model.wplane import zpk_w_to_z

        return zpk_w_to_z(g, period)
    if method == "zoh":
        from ..model.sampled import zoh_rows

        num, den = g.num_den()
        nz, dz = zoh_rows(num[None, :], den[None, :], period)
        return ZPK.from_coeffs(nz[0], dz[0])
    import control

    sys = control.sample_system(g.to_control(), period, method=method)
    return ZPK.from_coeffs(np.asarray(sys.num[0][0], float), np.asarray(sys.den[0][0], float))


def parse_tf(value: Any) -> ZPK:
    """A spec-file transfer function: number, ``{num, den}`` or ``{gain, zeros, poles}``.

    Coefficients and gains may be constant expressions such as ``"1/16"``;
    complex roots are strings such as ``"-2.8+2.8566j"`` with both members of
    a conjugate pair listed.
    """
    if isinstance(value, bool):
        raise SpecError("expected a number or a transfer function table, got a boolean")
    if isinstance(value, int | float | str):
        v = _constant(value, "value")
        return ZPK.constant(v)
    if not isinstance(value, Mapping):
        raise SpecError(f"expected a number, {{num, den}} or {{gain, zeros, poles}}, got "
                        f"{_kind(value)}")
    keys = set(value)
    if keys & _TF_COEFF_KEYS and keys & _TF_ZPK_KEYS:
        raise SpecError("mixes {num, den} and {gain, zeros, poles} forms")
    if keys & _TF_COEFF_KEYS or not keys:
        for key in keys - _TF_COEFF_KEYS:
            hint = _nearest(key, _TF_COEFF_KEYS | _TF_ZPK_KEYS)
            raise SpecError(f"unknown transfer function key '{key}'"
                            + (f"; did you mean '{hint}'?" if hint else ""))
        for key in ("num", "den"):
            if key not in value:
                raise SpecError(f"transfer function is missing '{key}'")
        num = _coeff_list(value["num"], "num")
        den = _coeff_list(value["den"], "den")
        if np.all(den == 0):
            raise SpecError("denominator is identically zero")
        if np.all(num == 0):
            raise SpecError("numerator is identically zero")
        try:
            with np.errstate(all="ignore"):
                return ZPK.from_coeffs(num, den)
        except ValueError as exc:  # includes numpy.linalg.LinAlgError
            raise SpecError(f"invalid transfer function: {exc} (do the coefficients span "
                            "too many decades? write it as {gain, zeros, poles})") from None
    for key in keys - _TF_ZPK_KEYS:
        hint = _nearest(key, _TF_COEFF_KEYS | _TF_ZPK_KEYS)
        raise SpecError(f"unknown transfer function key '{key}'"
                        + (f"; did you mean '{hint}'?" if hint else ""))
    if "gain" not in value:
        raise SpecError("zpk transfer function is missing 'gain'")
    gain = _constant(value["gain"], "gain")
    zeros = _root_list(value.get("zeros", []), "zeros")
    poles = _root_list(value.get("poles", []), "poles")
    try:
        return ZPK(gain, zeros, poles)
    except ValueError as exc:
        raise SpecError(f"invalid zpk transfer function: {exc} (list both members of each "
                        "complex pair)") from None


def _constant(value: Any, what: str) -> float:
    if isinstance(value, bool) or not isinstance(value, int | float | str):
        raise SpecError(f"{what}: expected a number, got {_kind(value)}")
    expr = parse_expression(value, (), what=what)
    v = float(expr.evaluate({}))
    if not math.isfinite(v):
        raise SpecError(f"{what}: must be finite, got {v}")
    return v


def _coeff_list(value: Any, what: str) -> np.ndarray:
    if not isinstance(value, list) or not value:
        raise SpecError(f"'{what}' must be a non-empty list of coefficients")
    if len(value) > 64:
        raise SpecError(f"'{what}' has more than 64 coefficients")
    return np.array([_constant(c, f"{what}[{i}]") for i, c in enumerate(value)])


def _root_list(value: Any, what: str) -> np.ndarray:
    if not isinstance(value, list):
        raise SpecError(f"'{what}' must be a list of roots")
    if len(value) > 64:
        raise SpecError(f"'{what}' has more than 64 roots")
    out = []
    for i, r in enumerate(value):
        if isinstance(r, bool):
            raise SpecError(f"{what}[{i}]: expected a number or a complex string")
        if isinstance(r, int | float):
            c = complex(_as_float(r), 0.0)
        elif isinstance(r, str):
            try:
                c = complex(r.replace(" ", ""))
            except ValueError:
                raise SpecError(f"{what}[{i}]: cannot read {r!r} as a complex number "
                                "(write e.g. \"-2.8+2.8566j\")") from None
        elif isinstance(r, list) and len(r) == 2 and all(
                isinstance(x, int | float) and not isinstance(x, bool) for x in r):
            c = complex(_as_float(r[0]), _as_float(r[1]))
        else:
            raise SpecError(f"{what}[{i}]: expected a number, a complex string or [re, im]")
        if not (math.isfinite(c.real) and math.isfinite(c.imag)):
            raise SpecError(f"{what}[{i}]: must be finite")
        out.append(c)
    return np.array(out, dtype=complex)


def _as_float(value: int | float) -> float:
    try:
        return float(value)
    except OverflowError:  # an integer beyond the float range
        return math.inf if value > 0 else -math.inf


def _kind(value: Any) -> str:
    if isinstance(value, bool):
        return "a boolean"
    if isinstance(value, Mapping):
        return "a table"
    if isinstance(value, list):
        return "a list"
    if isinstance(value, str):
        return f"the string {value!r}"
    if isinstance(value, int | float):
        return f"the number {value!r}"
    return type(value).__name__

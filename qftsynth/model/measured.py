"""Measured plants: a family of frequency responses read from a CSV file.

A rig gives P(jω) of several plants (operating points, units, repeated
runs), each at the same frequencies, and no model. :class:`MeasuredPlant` is
that family as a :class:`~qftsynth.PlantFamily`:

* its one "parameter" is ``case``, the position (0, 1, …) of a case in the
  file (in the order cases first appear); a parameter row holds such an
  index, and the family's samples are exactly its cases
  (:meth:`MeasuredPlant.cases`): design templates and verification both use
  every case, and there is no continuous parameter box to search;
* the nominal plant (for L0 = P0·G) is the case named by ``nominal_case``,
  by default the first case of the file;
* between measured frequencies P(jω) is interpolated linearly in log ω, in
  log |P| and in the phase unwrapped along frequency (a straight line on a
  Bode plot); at a measured frequency the data are returned as they are; a
  frequency outside [lowest, highest] measured one is refused;
* there are no polynomials (``polynomials`` returns None) and no LTI model:
  closed-loop stability is judged by the Nyquist criterion
  (:mod:`qftsynth.lti.nyquist`) with the declared ``unstable_poles`` (open-loop
  RHP poles, the same for every case) and ``integrators`` (poles at s = 0).

CSV format (:func:`read_frd_csv`): a header row naming the columns ``case``,
``omega``, ``re``, ``im`` (any order); one row per case and frequency;
ω in rad/s, P(jω) = re + j·im; blank lines and lines starting with ``#``
are skipped.

Takes: a CSV path (or arrays).  Returns: :class:`FrequencyData`,
:class:`MeasuredPlant`.
"""

from __future__ import annotations

import csv
import math
import os
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ..errors import QFTError, SpecError
from ..lti.nyquist import NyquistPlant, NyquistVerdict
from .plant import Parameter, PlantFamily, PlantResponse

__all__ = ["FrequencyData", "MeasuredPlant", "read_frd_csv", "measured_notes", "FRD_COLUMNS"]

#: the columns of a frequency-response CSV file
FRD_COLUMNS = ("case", "omega", "re", "im")
# a file larger than this many data rows is refused before it fills memory
_MAX_ROWS = 2_000_000
_MAX_CASES = 250_000
# a measured frequency and a requested one this close (relative) are the same
_SAME_OMEGA = 1e-12


@dataclass(frozen=True)
class FrequencyData:
    """Frequency responses of several cases at common frequencies.

    Attributes
    ----------
    omega : ndarray, shape (n_freq,) [rad/s]
        Increasing, > 0, at least 2.
    response : ndarray of complex, shape (n_cases, n_freq)
        P(jω) of each case, finite and nonzero.
    labels : tuple of str, length n_cases
        The ``case`` column's values, in the order cases first appear.
    source : str or None
        The file read.
    """

    omega: np.ndarray
    response: np.ndarray
    labels: tuple[str, ...]
    source: str | None = None

    def __post_init__(self) -> None:
        omega = np.asarray(self.omega, dtype=float).reshape(-1)
        resp = np.atleast_2d(np.asarray(self.response, dtype=complex))
        labels = tuple(str(x) for x in self.labels)
        if omega.size < 2:
            raise SpecError(f"measured data need at least 2 frequencies, got {omega.size}")
        if not np.all(np.isfinite(omega)) or np.any(omega <= 0) or np.any(np.diff(omega) <= 0):
            raise SpecError("measured frequencies must be finite, > 0 and increasing")
        if resp.shape != (len(labels), omega.size):
            raise SpecError(f"measured response must be (n_cases, n_freq) = ({len(labels)}, "
                            f"{omega.size}), got {resp.shape}")
        if len(set(labels)) != len(labels):
            raise SpecError("case labels must be unique")
        if not np.all(np.isfinite(resp)) or np.any(resp == 0):
            raise SpecError("measured responses must be finite and nonzero")
        object.__setattr__(self, "omega", omega)
        object.__setattr__(self, "response", resp)
        object.__setattr__(self, "labels", labels)


def read_frd_csv(path: str | os.PathLike[str]) -> FrequencyData:
    """Read a frequency-response CSV file (columns case, omega, re, im).

    Parameters
    ----------
    path : str or PathLike

    Returns
    -------
    FrequencyData

    Raises
    ------
    SpecError
        Unreadable file; no header, a missing, repeated or unknown column; a row
        with the wrong number of fields, an empty case, a value that is not a
        number or not finite, ω ≤ 0, P = 0; a frequency repeated within a case;
        cases with different frequencies; fewer than 2 frequencies. The message
        names the file, the line and the column.
    """
    name = str(path)
    try:
        text = Path(path).read_bytes().decode("utf-8-sig")
    except OSError as exc:
        raise SpecError(f"cannot read data file {name} ({exc.strerror or exc})") from None
    except UnicodeDecodeError:
        raise SpecError(f"data file {name} is not UTF-8 text") from None
    rows = csv.reader(text.splitlines())
    header = None
    col: dict[str, int] = {}
    cases: dict[str, dict[float, tuple[complex, int]]] = {}
    first_line: dict[str, int] = {}
    n_rows = 0
    for line_no, fields in enumerate(rows, start=1):
        if not fields or all(not f.strip() for f in fields) or fields[0].lstrip().startswith("#"):
            continue
        fields = [f.strip() for f in fields]
        if header is None:
            header = fields
            col = _header(header, name, line_no)
            continue
        if len(fields) != len(header):
            raise SpecError(f"{name}, line {line_no}: {len(fields)} fields, the header has "
                            f"{len(header)} ({', '.join(header)})")
        n_rows += 1
        if n_rows > _MAX_ROWS:
            raise SpecError(f"{name}: more than {_MAX_ROWS:,} data rows")
        label = fields[col["case"]]
        if not label:
            raise SpecError(f"{name}, line {line_no}, column 'case': empty case label")
        w = _number(fields[col["omega"]], name, line_no, "omega")
        re = _number(fields[col["re"]], name, line_no, "re")
        im = _number(fields[col["im"]], name, line_no, "im")
        if w <= 0:
            raise SpecError(f"{name}, line {line_no}, column 'omega': frequency {w:g} rad/s "
                            "must be > 0")
        if re == 0.0 and im == 0.0:
            raise SpecError(f"{name}, line {line_no}, columns 're', 'im': the response is 0 "
                            "(a measured plant needs a nonzero response at every frequency)")
        at = cases.setdefault(label, {})
        if label not in first_line:
            first_line[label] = line_no
            if len(cases) > _MAX_CASES:
                raise SpecError(f"{name}: more than {_MAX_CASES:,} cases")
        if w in at:
            raise SpecError(f"{name}, line {line_no}, column 'omega': frequency {w:g} rad/s "
                            f"repeats line {at[w][1]} of case '{label}'")
        at[w] = (complex(re, im), line_no)
    if header is None:
        raise SpecError(f"{name}: no header row (expected the columns "
                        f"{', '.join(FRD_COLUMNS)})")
    if not cases:
        raise SpecError(f"{name}: no data rows after the header")
    labels = list(cases)
    omega = np.array(sorted(cases[labels[0]]), dtype=float)
    reference = set(cases[labels[0]])
    for label in labels[1:]:
        have = set(cases[label])
        if have != reference:
            missing = sorted(reference - have)
            extra = sorted(have - reference)
            if extra:
                line = cases[label][extra[0]][1]
                what = (f"line {line}, column 'omega': case '{label}' has frequency "
                        f"{extra[0]:g} rad/s, which case '{labels[0]}' lacks")
            else:
                what = (f"line {first_line[label]}, column 'omega': case '{label}' lacks "
                        f"frequency {missing[0]:g} rad/s of case '{labels[0]}'")
            raise SpecError(f"{name}, {what} (every case must have the same frequencies)")
    if omega.size < 2:
        raise SpecError(f"{name}: {omega.size} frequency per case; the data need at least 2")
    resp = np.array([[cases[label][w][0] for w in omega] for label in labels], dtype=complex)
    return FrequencyData(omega, resp, tuple(labels), source=name)


def _header(header: list[str], name: str, line_no: int) -> dict[str, int]:
    col: dict[str, int] = {}
    for i, h in enumerate(header):
        key = h.lower()
        if key not in FRD_COLUMNS:
            raise SpecError(f"{name}, line {line_no}: unknown column '{h}' (the columns are "
                            f"{', '.join(FRD_COLUMNS)})")
        if key in col:
            raise SpecError(f"{name}, line {line_no}: column '{h}' appears twice")
        col[key] = i
    for key in FRD_COLUMNS:
        if key not in col:
            raise SpecError(f"{name}, line {line_no}: missing column '{key}' in the header "
                            f"(the columns are {', '.join(FRD_COLUMNS)})")
    return col


def _number(text: str, name: str, line_no: int, column: str) -> float:
    try:
        value = float(text)
    except ValueError:
        raise SpecError(f"{name}, line {line_no}, column '{column}': not a number: "
                        f"{text!r}") from None
    if not math.isfinite(value):
        raise SpecError(f"{name}, line {line_no}, column '{column}': must be finite, got "
                        f"{text!r}")
    return value


class MeasuredPlant(PlantFamily):
    """A plant family given by measured frequency responses (one plant per case).

    Parameters
    ----------
    data : FrequencyData
    unstable_poles : int
        Open-loop poles of every case in the open right half plane.
    integrators : int
        Poles of every case at s = 0 (the plant's type), for the Nyquist contour's
        indentation.
    nominal_case : str, optional
        Label of the nominal case (default: the first).

    Notes
    -----
    Parameter rows hold case indices (``case`` = 0 … n_cases − 1); a row that is
    not such an index is refused. ``response`` interpolates between measured
    frequencies (module docstring) and refuses a frequency outside the data's range.
    """

    def __init__(self, data: FrequencyData, *, unstable_poles: int = 0, integrators: int = 0,
                 nominal_case: str | None = None) -> None:
        if not isinstance(data, FrequencyData):
            raise SpecError("MeasuredPlant needs FrequencyData")
        for what, v in (("unstable_poles", unstable_poles), ("integrators", integrators)):
            if isinstance(v, bool) or not isinstance(v, int | np.integer) or v < 0:
                raise SpecError(f"{what} must be a whole number >= 0, got {v!r}",
                                table="plant", key=what)
        self.data = data
        self.unstable_poles = int(unstable_poles)
        self.integrators = int(integrators)
        labels = data.labels
        if nominal_case is None:
            nominal = 0
        elif str(nominal_case) in labels:
            nominal = labels.index(str(nominal_case))
        else:
            shown = ", ".join(repr(x) for x in labels[:8]) + (", …" if len(labels) > 8 else "")
            raise SpecError(f"no case {str(nominal_case)!r} in the data (cases: {shown})",
                            table="plant", key="nominal_case")
        self.nominal_index = nominal
        n = len(labels)
        self.parameters = (Parameter("case", 0.0, float(n - 1), float(nominal)),)
        self._log_mag = np.log(np.abs(data.response))
        self._phase = np.unwrap(np.angle(data.response), axis=1)
        self._log_omega = np.log(data.omega)

    # -- what the rest of the pipeline asks ----------------------------------
    @property
    def omega(self) -> np.ndarray:
        """The measured frequencies [rad/s], shape (n_freq,)."""
        return self.data.omega

    @property
    def labels(self) -> tuple[str, ...]:
        return self.data.labels

    @property
    def n_cases(self) -> int:
        return len(self.data.labels)

    def cases(self) -> np.ndarray:
        """Every case as a parameter row, shape (n_cases, 1)."""
        return np.arange(self.n_cases, dtype=float)[:, None]

    def measured_omega(self) -> np.ndarray:
        return self.data.omega

    def label_of(self, row: Sequence[float] | np.ndarray | float) -> str:
        """The case label of a parameter row (or a case index)."""
        return self.labels[self._indices(np.reshape(np.asarray(row, float), (-1, 1)))[0]]

    def nyquist_plant(self, row: np.ndarray | None = None) -> NyquistPlant:
        """One case (default the nominal) for the synthesizer's stability checks."""
        i = self.nominal_index if row is None else \
            self._indices(np.reshape(np.asarray(row, float), (-1, 1)))[0]
        return NyquistPlant(self.data.omega, self.data.response[i], self.unstable_poles,
                            self.integrators)

    # -- PlantFamily --------------------------------------------------------
    def response(self, values: np.ndarray, omega: np.ndarray, *, n_jobs: int = 1
                 ) -> PlantResponse:
        """P(jω) of the cases in ``values`` (n, 1) at ``omega`` (n_freq,), measured or
        interpolated; den is 1."""
        idx = self._indices(values)
        num = self.interpolate(omega)[idx]
        return PlantResponse(num, np.ones_like(num))

    def interpolate(self, omega: np.ndarray) -> np.ndarray:
        """Every case at ``omega`` [rad/s], shape (n_cases, n_freq), complex.

        Linear in log ω of log |P| and of the unwrapped phase; the data themselves
        at a measured frequency.

        Raises
        ------
        QFTError
            A frequency outside the measured range.
        """
        omega = np.asarray(omega, dtype=float).reshape(-1)
        lo, hi = self.data.omega[0], self.data.omega[-1]
        outside = (omega < lo * (1 - _SAME_OMEGA)) | (omega > hi * (1 + _SAME_OMEGA)) | \
            ~np.isfinite(omega)
        if np.any(outside):
            w = omega[outside][0]
            raise QFTError(f"ω = {w:g} rad/s is outside the measured frequencies "
                           f"[{lo:g}, {hi:g}] rad/s"
                           + (f" of {self.data.source}" if self.data.source else "")
                           + ": nothing is known there")
        with np.errstate(divide="ignore"):
            q = np.log(np.clip(omega, lo, hi))
        lw = self._log_omega
        j = np.clip(np.searchsorted(lw, q), 1, lw.size - 1)
        t = (q - lw[j - 1]) / (lw[j] - lw[j - 1])
        log_mag = self._log_mag[:, j - 1] * (1 - t) + self._log_mag[:, j] * t
        phase = self._phase[:, j - 1] * (1 - t) + self._phase[:, j] * t
        out = np.exp(log_mag + 1j * phase)
        near = np.clip(np.searchsorted(lw, q), 0, lw.size - 1)
        for cand in (near, np.maximum(near - 1, 0)):
            hit = np.abs(self.data.omega[cand] - omega) <= _SAME_OMEGA * omega
            out[:, hit] = self.data.response[:, cand[hit]]
        return out

    def polynomials(self, values: np.ndarray) -> None:
        return None

    def lti(self, values: np.ndarray):
        raise NotImplementedError("a measured plant has no model (no poles, no state space): "
                                  "its closed loops are judged by the Nyquist criterion")

    def validate(self, values: np.ndarray) -> None:
        self._indices(values)

    def _indices(self, values: np.ndarray) -> np.ndarray:
        v = np.atleast_2d(np.asarray(values, dtype=float))
        if v.ndim != 2 or v.shape[1] != 1:
            raise QFTError(f"a measured plant's parameter rows are (n, 1) case indices, got "
                           f"shape {v.shape}")
        idx = np.rint(v[:, 0])
        bad = ~np.isfinite(v[:, 0]) | (np.abs(v[:, 0] - idx) > 1e-9) | (idx < 0) | \
            (idx > self.n_cases - 1)
        if np.any(bad):
            raise QFTError(f"case {v[bad, 0][0]!r} is not one of the {self.n_cases} measured "
                           f"cases (0 … {self.n_cases - 1}): a measured family has no "
                           "plants between its cases")
        return idx.astype(int)


def measured_notes(plant: MeasuredPlant, verdict: NyquistVerdict | None = None,
                   rows: np.ndarray | None = None) -> list[str]:
    """Report lines for a measured family: what the check covers (and what not), and
    the Nyquist verdict of each verified case (``rows``: their case indices, default
    every case in order)."""
    w = plant.omega
    src = f" from {Path(plant.data.source).name}" if plant.data.source else ""
    out = [f"measured plant: {plant.n_cases} case{'s' if plant.n_cases > 1 else ''}{src} at "
           f"{w.size} frequencies, {w[0]:.4g} … {w[-1]:.4g} rad/s; nominal case "
           f"'{plant.labels[plant.nominal_index]}'. Specs are checked at the measured "
           "frequencies only: nothing is known between them (a resonance peak between two "
           "measured frequencies is not seen), nor outside their range"]
    if verdict is None:
        return out
    idx = np.arange(verdict.known.size) if rows is None else np.asarray(rows, int)
    stable = int(np.sum(verdict.stable))
    unknown = np.flatnonzero(~verdict.known)
    unstable = np.flatnonzero(verdict.known & (verdict.rhp_poles != 0))
    text = (f"closed-loop stability by the Nyquist criterion on the measured frequencies "
            f"(unstable_poles = {plant.unstable_poles}, integrators = {plant.integrators}): "
            f"{stable} of {verdict.known.size} cases stable")
    if unstable.size:
        text += "; unstable: " + ", ".join(
            f"'{plant.labels[idx[i]]}' (Z = {int(verdict.rhp_poles[i])})" for i in unstable[:8])
        text += ", …" if unstable.size > 8 else ""
    if unknown.size:
        text += "; unknown (not certified): " + ", ".join(
            f"'{plant.labels[idx[i]]}': {verdict.reasons[i]}" for i in unknown[:4])
        text += ", …" if unknown.size > 4 else ""
    out.append(text + ". The count assumes that 1 + L turns by less than 180° between "
               "neighbouring measured frequencies, that below the lowest one the plant "
               "follows its low-frequency asymptote (the controller is evaluated exactly "
               "there) and that above the highest one the plant's magnitude does not rise "
               "(so that |L| stays below 1 there)")
    return out

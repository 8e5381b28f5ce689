"""Tracking bands narrowed for the search: problem-to-problem transforms that
give G room for the prefilter, or for the step targets.

Takes: Problem or tracking Spec.  Returns: Problem or Spec.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace

import numpy as np

from ..model.problem import Problem, Spec
from ..model.steptargets import derive_tracking_models

__all__ = ["NarrowedTracking", "StepNarrowed", "tightened", "narrowed_for_targets",
           "means_problem"]


@dataclass(frozen=True)
class NarrowedTracking(Spec):
    """A tracking spec whose band [lower, upper] is narrowed by ``margin_db`` (split
    between both sides), never by more than 40 % of its width at that frequency."""

    margin_db: float = 0.0

    def _raw(self, omega: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(upper, lower) before the margin: the spec's own models."""
        return Spec.upper_mag(self, omega), Spec.lower_mag(self, omega)

    def _shrink(self, omega: np.ndarray) -> np.ndarray:
        up, lo = self._raw(omega)
        width = 20 * np.log10(up / lo)
        m = np.minimum(self.margin_db, 0.4 * np.maximum(width, 0.0))
        return 10.0 ** (m / 40.0)

    def upper_mag(self, omega):
        return self._raw(omega)[0] / self._shrink(omega)

    def lower_mag(self, omega):
        return self._raw(omega)[1] * self._shrink(omega)


@dataclass(frozen=True)
class StepNarrowed(NarrowedTracking):
    """A tracking band narrowed where a missed step target says it matters, always
    inside the spec's own band (so a design meeting it meets the spec's).

    In dB about the band's centre line c(ω) with half-width h(ω), the new band is
    [c − s_lo·h, c + s_up·h], where each side keeps the share
    s(ω) = Π (1 − (1 − q)·w(ω)) of the factors below, w(ω) = 1/(1 + (ω/ω_e)⁴)
    fading the narrowing out above its edge ω_e:

    - ``q_settle`` both sides, up to ω_e = ω_n of the upper model (slow tails
      and a late settling are a low-frequency matter);
    - ``q_upper`` the upper side, up to 2·ω_n (overshoot is the peak of |F·T|);
    - ``q_lower`` the lower side, up to 2·ω_n (a slow rise is a low lower side).
    """

    q_settle: float = 1.0
    q_upper: float = 1.0
    q_lower: float = 1.0
    omega_n: float = 1.0

    def _raw(self, omega: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        omega = np.asarray(omega, dtype=float)
        up, lo = np.log(Spec.upper_mag(self, omega)), np.log(Spec.lower_mag(self, omega))
        c, h = (up + lo) / 2.0, np.maximum((up - lo) / 2.0, 0.0)

        def fade(q: float, edge: float) -> np.ndarray:
            return 1.0 - (1.0 - q) / (1.0 + (omega / edge) ** 4)

        settle = fade(self.q_settle, self.omega_n)
        s_up = settle * fade(self.q_upper, 2.0 * self.omega_n)
        s_lo = settle * fade(self.q_lower, 2.0 * self.omega_n)
        return np.exp(c + s_up * h), np.exp(c - s_lo * h)


def tightened(problem: Problem, margin_db: float) -> Problem:
    """The problem with each tracking band narrowed by ``margin_db``: the controller
    designed on it leaves the prefilter that much room."""
    if margin_db <= 0 or not problem.has_tracking:
        return problem
    specs = tuple(replace(s, margin_db=margin_db) if isinstance(s, NarrowedTracking)
                  else NarrowedTracking(s.kind, s.bound, s.lower, s.band, s.name,
                                         margin_db=margin_db) if s.kind == "tracking" else s
                  for s in problem.specs)
    return replace(problem, specs=specs)


def means_problem(problem: Problem, spec: Spec | None = None) -> Problem:
    """The problem the synthesizer shapes G on when the tracking spec has step
    targets: the band derived from them (or ``spec``, a band narrowed for them) as a
    plain tracking spec, the targets left out. It is the synthesis's means; the
    targets are checked on the problem itself (CONTRACT §6)."""
    tracking = problem.tracking_spec
    band = spec if spec is not None else tracking
    band = replace(band, step=None, name=f"{tracking.name} (derived band)")
    return replace(problem, specs=tuple(band if sp is tracking else sp for sp in problem.specs))


def narrowed_for_targets(tracking: Spec, missed, shares: dict[str, float] | None = None,
                         models=None) -> tuple[Spec, dict[str, float]]:
    """The tracking band of a step-target spec narrowed for the targets ``missed`` (their
    check rows), and the shares it keeps (:class:`StepNarrowed`): each missed target
    halves its side's share once per doubling of its miss, starting from ``shares``
    (all 1 by default). The band is a plain tracking spec (its targets left out).
    ``models``: the tracking models the band (``tracking.bound``, ``tracking.lower``)
    was derived from, when not from ``tracking.step`` itself (a looser band)."""
    models = models or derive_tracking_models(tracking.step)
    out = {"q_settle": 1.0, "q_upper": 1.0, "q_lower": 1.0, **(shares or {})}
    for c in missed:
        # halved once per doubling of the miss (fip_step misses settling 2.3-fold:
        # a quarter of the low-frequency band certifies where half did not);
        # not settled within the window: as if twice late, the next round sees more
        ratio = c.value / c.target if math.isfinite(c.value) else 4.0
        out[_SIDE[c.kind]] *= 0.5 ** min(4, max(1, math.ceil(math.log2(ratio))))
    band = StepNarrowed(tracking.kind, tracking.bound, tracking.lower, tracking.band,
                         tracking.name, omega_n=models.omega_n, **out)
    return band, out


_SIDE = {"step_overshoot": "q_upper", "step_settling_time": "q_settle",
         "step_rise_time": "q_lower", "step_final_value": "q_settle"}

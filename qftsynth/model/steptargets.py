"""Tracking bounds from step-response targets (CONTRACT §6).

Takes: :class:`StepTargets` (overshoot, settling time, optional rise time,
settling band).  Returns: :class:`TrackingModels`, the upper and lower
tracking models a(s), b(s) whose band b <= |F·L/(1+L)| <= a the synthesizer
works on, with the step metrics of each model.

Method (the recipe of the flywheel-pendulum paper's §III, made exact):

- **Upper model, the fastest acceptable response**: a second-order pair with
  one added real zero,
  a(s) = k_a·(s/z + 1)·ω_n² / (s² + 2ζω_n·s + ω_n²), the zero at z = 15·ζω_n
  (15 times the pair's real part, where the paper puts it: 1500 against
  100). The zero widens the band above ω_n, where feedback is expensive.
  ζ is solved so that a(s)'s own step overshoot *is* the target (the zero
  adds overshoot, so ζ comes out above the textbook −ln M/√(π² + ln² M)),
  then ω_n so that its settling time into the band *is* the target (for a
  fixed ζ the response only scales in time with 1/ω_n).
- **Lower model, the slowest acceptable response**: critically damped pair
  with one more real pole, b(s) = k_b / ((s/ω_b + 1)²·(s/p + 1)), the pole at
  p = 3·ζω_n of the upper model (the paper: 300 against 100). ω_b is solved
  so that b(s) settles into the band exactly at the target settling time,
  and raised if a rise-time target asks for a faster 10–90 % rise.
- When a rise-time target makes the lower model faster than the upper one
  somewhere (their band closing), the upper is sped up (ω_n raised, ζ and so
  its overshoot kept) just enough that the band is nowhere narrower than at DC.
- **DC gains** k_a = 1 + band/2 and k_b = 1 − band/2: a steady state inside
  the settling band, and a band of finite width at low frequency where a
  loop without integral action could not narrow the family's spread to
  nothing (the paper's α and β have 1.0101 and 0.9905 for a 2 % band).

Both models' responses are computed exactly (zero-order-hold exact
discretization, :func:`qftsynth.lti.steps.step_batch`, 10,001 samples: 40,001 give
the same models to 1e-7) and the targets are solved with Brent's method, so
the models meet them to the sampling resolution. That the family's responses
F·L/(1+L) meet the targets is a separate question, answered by verification
(``check`` rows of their own).

References
----------
Horowitz, I., "Quantitative Feedback Design Theory (QFT)", QFT Publications,
1993, ch. 3 (tracking models from time-domain figures of merit).
Houpis, C. H., Rasmussen, S. J., Garcia-Sanz, M., "Quantitative Feedback
Theory: Fundamentals and Applications", 2nd ed., CRC Press, 2006, §3.3.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from functools import lru_cache

import numpy as np
from scipy.optimize import brentq

from ..errors import SpecError
from ..lti.steps import step_batch
from ..lti.tf import ZPK

__all__ = ["StepTargets", "StepMetrics", "TrackingModels", "step_metrics",
           "derive_tracking_models", "target_excess", "TARGET_KINDS", "UPPER_ZERO_RATIO",
           "LOWER_POLE_RATIO", "MODEL_ROOM"]

#: the upper model's zero, in multiples of its pair's real part ζω_n
UPPER_ZERO_RATIO = 15.0
#: the lower model's third pole, in multiples of the upper pair's real part
LOWER_POLE_RATIO = 3.0
#: samples of the models' own step responses
_MODEL_SAMPLES = 10_001
#: the derived models settle (and rise) within this share of the targets' times: a
#: family inside the band then has room to settle by the target itself (a model
#: settling exactly at the target puts the family's slowest plants right on it)
MODEL_ROOM = 0.85
#: the check kinds of the targets, in the order of the report's rows
TARGET_KINDS = ("step_overshoot", "step_settling_time", "step_rise_time", "step_final_value")


@dataclass(frozen=True)
class StepTargets:
    """Step-response targets of a tracking spec.

    Attributes
    ----------
    overshoot : float
        Largest overshoot above the final value, a fraction of it (0.2 = 20 %);
        0 < overshoot < 1.
    settling_time : float [s]
        Time after which the response stays within ``settling_band`` of its
        final value.
    rise_time : float or None [s]
        Longest 10–90 % rise time (optional).
    settling_band : float
        Settling band, a fraction of the final value (default 0.02).
    """

    overshoot: float
    settling_time: float
    rise_time: float | None = None
    settling_band: float = 0.02

    def __post_init__(self) -> None:
        def finite(name: str) -> float:
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, int | float) or not math.isfinite(v):
                raise SpecError(f"step target '{name}' must be a finite number, got {v!r}",
                                key=name)
            object.__setattr__(self, name, float(v))
            return float(v)

        if not 0.0 < finite("overshoot") < 1.0:
            raise SpecError(f"step target 'overshoot' is a fraction of the final value in "
                            f"(0, 1), got {self.overshoot:g} (20 % is 0.2)", key="overshoot")
        if finite("settling_time") <= 0.0:
            raise SpecError(f"step target 'settling_time' must be > 0 s, got "
                            f"{self.settling_time:g}", key="settling_time")
        if not 0.0 < finite("settling_band") < 0.5:
            raise SpecError(f"step target 'settling_band' is a fraction of the final value "
                            f"in (0, 0.5), got {self.settling_band:g} (2 % is 0.02)",
                            key="settling_band")
        if self.rise_time is not None:
            if finite("rise_time") <= 0.0:
                raise SpecError(f"step target 'rise_time' must be > 0 s, got "
                                f"{self.rise_time:g}", key="rise_time")
            if self.rise_time >= self.settling_time:
                raise SpecError(f"step target 'rise_time' {self.rise_time:g} s must be "
                                f"shorter than 'settling_time' {self.settling_time:g} s",
                                key="rise_time")

    def describe(self) -> str:
        parts = [f"overshoot ≤ {100 * self.overshoot:g} %",
                 f"settling into ±{100 * self.settling_band:g} % within "
                 f"{_seconds(self.settling_time)}"]
        if self.rise_time is not None:
            parts.append(f"10–90 % rise within {_seconds(self.rise_time)}")
        return ", ".join(parts)


@dataclass(frozen=True)
class StepMetrics:
    """Step-response figures of one stable system.

    overshoot : fraction of the final value; settling_time, rise_time : [s]
    (inf when not settled, or not reaching 90 %, within the window).
    """

    overshoot: float
    settling_time: float
    rise_time: float
    final: float


@dataclass(frozen=True)
class TrackingModels:
    """Upper and lower tracking models derived from :class:`StepTargets`."""

    targets: StepTargets
    upper: ZPK
    lower: ZPK
    upper_metrics: StepMetrics
    lower_metrics: StepMetrics
    zeta: float
    omega_n: float
    omega_lower: float

    def lines(self) -> list[str]:
        """Human-readable derivation (report, CLI)."""
        u, lo = self.upper_metrics, self.lower_metrics
        return [
            f"step targets: {self.targets.describe()}",
            f"upper model a(s) = {_zpk_text(self.upper)}: ζ = {self.zeta:.4f}, "
            f"ω_n = {self.omega_n:.4g} rad/s; its step: overshoot {100 * u.overshoot:.2f} %, "
            f"settling {_seconds(u.settling_time)}, rise {_seconds(u.rise_time)}",
            f"lower model b(s) = {_zpk_text(self.lower)}: its step: overshoot "
            f"{100 * lo.overshoot:.2f} %, settling {_seconds(lo.settling_time)}, rise "
            f"{_seconds(lo.rise_time)}",
        ]


def step_metrics(model: ZPK, band: float, t_end: float | None = None,
                 n_t: int = _MODEL_SAMPLES) -> StepMetrics:
    """Overshoot, settling time into ``band`` and 10–90 % rise time of a stable ZPK.

    The sampled response is exact at the samples; the settling time and the
    crossings are interpolated linearly between the two samples around them.
    """
    if model.poles.size == 0 or np.any(model.poles.real >= 0.0):
        raise ValueError("step_metrics needs a strictly stable model with poles")
    if t_end is None:
        slow = float(np.min(-model.poles.real))
        t_end = (-math.log(band * 0.05) + 2.0 * model.poles.size) / slow
    num, den = model.num_den()
    r = step_batch(num[None, :], den[None, :], t_end, n_t, keep=1, tol=band)
    t, y, final = r.t, r.curves[0], float(r.final[0])
    overshoot = max(0.0, (float(y.max()) - final) / abs(final))
    dev = np.abs(y - final) - band * abs(final)
    out = np.flatnonzero(dev > 0)
    if out.size == 0:
        settling = 0.0
    elif out[-1] >= t.size - 1:
        settling = math.inf
    else:
        k = int(out[-1])
        settling = float(t[k] + (t[k + 1] - t[k]) * dev[k] / (dev[k] - dev[k + 1]))
    rise = _crossing(t, y, 0.9 * final) - _crossing(t, y, 0.1 * final)
    return StepMetrics(overshoot, settling, rise, final)


def target_excess(t: np.ndarray, y: np.ndarray, final: np.ndarray, targets: StepTargets,
                  room: float = 1.0) -> dict[str, np.ndarray]:
    """Each target's excess [dB] for a batch of step responses, continuous in them.

    Parameters
    ----------
    t : ndarray, shape (n_t,) [s]
    y : ndarray, shape (n, n_t)
        Step responses on ``t``.
    final : ndarray, shape (n,)
        Their final values.
    targets : StepTargets
    room : float
        The targets scaled by this (0.9: each met with 10 % to spare).

    Returns
    -------
    dict of kind to ndarray, shape (n,)
        ``step_overshoot``: 20·log10(overshoot/target); ``step_settling_time``:
        20·log10(largest |y − final|/|final| from the settling time on, over the
        band): ≤ 0 exactly when the response has settled by then, and continuous
        in the response where the settling time itself jumps as a peak crosses
        the band; ``step_rise_time`` (when targeted): 20·log10(rise/target). NaN
        or infinite responses give +inf.
    """
    y = np.atleast_2d(np.asarray(y, dtype=float))
    final = np.asarray(final, dtype=float).reshape(-1)
    with np.errstate(divide="ignore", invalid="ignore"):
        rel = y / final[:, None]
        overshoot = np.max(rel, axis=1) - 1.0
        t_s = room * targets.settling_time
        k = int(np.searchsorted(t, t_s))
        tail = rel[:, k:] if k < t.size else rel[:, -1:]
        if 0 < k < t.size:  # the value at t_s itself, between its two samples
            a = (t_s - t[k - 1]) / (t[k] - t[k - 1])
            at = (1 - a) * rel[:, k - 1] + a * rel[:, k]
            tail = np.concatenate([at[:, None], tail], axis=1)
        dev = np.max(np.abs(tail - 1.0), axis=1)
        out = {"step_overshoot": 20 * np.log10(np.maximum(overshoot, 1e-12)
                                               / (room * targets.overshoot)),
               "step_settling_time": 20 * np.log10(np.maximum(dev, 1e-12)
                                                   / targets.settling_band)}
        if targets.rise_time is not None:
            rise = np.array([_crossing(t, r, 0.9) - _crossing(t, r, 0.1) for r in rel])
            out["step_rise_time"] = 20 * np.log10(rise / (room * targets.rise_time))
        out["step_final_value"] = 20 * np.log10(np.maximum(np.abs(final - 1.0), 1e-12)
                                                / (room * targets.settling_band))
    bad = ~np.all(np.isfinite(rel), axis=1) | ~np.isfinite(final) | (final == 0)
    for v in out.values():
        v[bad | np.isnan(v)] = np.inf
    return out


def _crossing(t: np.ndarray, y: np.ndarray, level: float) -> float:
    above = np.flatnonzero(y >= level) if level > 0 else np.flatnonzero(y <= level)
    if above.size == 0:
        return math.inf
    k = int(above[0])
    if k == 0:
        return float(t[0])
    return float(t[k - 1] + (t[k] - t[k - 1]) * (level - y[k - 1]) / (y[k] - y[k - 1]))


def _upper(zeta: float, omega_n: float, dc: float) -> ZPK:
    z = UPPER_ZERO_RATIO * zeta * omega_n
    poles = np.roots([1.0, 2.0 * zeta * omega_n, omega_n ** 2])
    # a(s) = dc·ω_n²/z · (s + z)/(s² + 2ζω_n s + ω_n²): a(0) = dc
    return ZPK(dc * omega_n ** 2 / z, [-z], poles)


def _lower(omega_b: float, pole: float, dc: float) -> ZPK:
    return ZPK(dc * omega_b ** 2 * pole, [], [-omega_b, -omega_b, -pole])


@lru_cache(maxsize=64)
def derive_tracking_models(targets: StepTargets) -> TrackingModels:
    """Upper and lower tracking models whose own step responses meet ``targets``.

    See the module docstring for the method.

    Raises
    ------
    SpecError
        When no model of the form meets the targets (an overshoot below what
        the upper model's zero alone causes at ζ = 3).
    """
    band = targets.settling_band
    dc_up, dc_lo = 1.0 + band / 2.0, 1.0 - band / 2.0

    def overshoot_gap(zeta: float) -> float:
        return step_metrics(_upper(zeta, 1.0, 1.0), band).overshoot - targets.overshoot

    z_lo, z_hi = 0.02, 3.0
    if overshoot_gap(z_hi) > 0.0:
        raise SpecError(f"step target overshoot {targets.overshoot:g} is below what the upper "
                        "model's zero alone gives; give a larger overshoot", key="overshoot")
    if overshoot_gap(z_lo) < 0.0:
        raise SpecError(f"step target overshoot {targets.overshoot:g} is above what a "
                        "second-order model with ζ = 0.02 gives", key="overshoot")
    zeta = float(brentq(overshoot_gap, z_lo, z_hi, xtol=1e-7))
    # for a fixed ζ the response scales in time: settling = τ(ζ)/ω_n
    tau = step_metrics(_upper(zeta, 1.0, 1.0), band).settling_time
    settle = MODEL_ROOM * targets.settling_time
    rise = None if targets.rise_time is None else MODEL_ROOM * targets.rise_time
    omega_n = tau / settle
    upper = _upper(zeta, omega_n, dc_up)
    pole = LOWER_POLE_RATIO * zeta * omega_n

    def lower_gap(omega_b: float, what: str, goal: float) -> float:
        m = step_metrics(_lower(omega_b, pole, 1.0), band)
        return getattr(m, what) - goal

    omega_b = _solve_rate(lambda w: lower_gap(w, "settling_time", settle), omega_n)
    if rise is not None and lower_gap(omega_b, "rise_time", rise) > 0.0:
        omega_b = _solve_rate(lambda w: lower_gap(w, "rise_time", rise), omega_b)
    lower = _lower(omega_b, pole, dc_lo)
    # a rise-time target can ask the lower model to rise faster than the upper one:
    # the upper, the fastest acceptable response, is then sped up (ζ and so its
    # overshoot kept) just enough that the band is nowhere narrower than at DC
    w = omega_b * np.logspace(-3, 3, 601)

    def closing(scale: float) -> float:
        up = np.abs(_upper(zeta, scale * omega_n, dc_up).freqresp(w))
        return float(np.min(up / np.abs(lower.freqresp(w)))) - dc_up / dc_lo * (1 - 1e-9)

    if closing(1.0) < 0.0:
        hi = 2.0
        while closing(hi) < 0.0:
            hi *= 2.0
            if hi > 1e6:
                raise SpecError("step targets: no upper model of the form stays above the "
                                "lower one", key="rise_time")
        omega_n *= float(brentq(closing, hi / 2.0 if hi > 2.0 else 1.0, hi, xtol=1e-6))
        upper = _upper(zeta, omega_n, dc_up)
    return TrackingModels(targets, upper, lower, step_metrics(upper, band),
                          step_metrics(lower, band), zeta, omega_n, omega_b)


def _solve_rate(gap, start: float) -> float:
    """The rate w > 0 with gap(w) = 0, gap decreasing in w (a faster system settles or
    rises sooner): bracket by doubling/halving from ``start``, then Brent."""
    lo = hi = start
    for _ in range(60):
        if gap(hi) <= 0.0:
            break
        hi *= 2.0
    else:
        raise SpecError("step targets: no lower model meets them")
    for _ in range(60):
        if gap(lo) > 0.0:
            break
        lo /= 2.0
    return float(brentq(gap, lo, hi, xtol=1e-9 * hi))


def _seconds(t: float) -> str:
    if not math.isfinite(t):
        return "never"
    if t < 1.0:
        return f"{1e3 * t:.4g} ms"
    return f"{t:.4g} s"


def _zpk_text(g: ZPK) -> str:
    """gain·(s + a)(s² + bs + c)/(...) with repeated factors as powers."""
    def part(roots: np.ndarray) -> str:
        factors: list[str] = []
        for r in roots:
            if r.imag < 0.0:
                continue
            if r.imag == 0.0:
                factors.append(f"(s + {-r.real:.5g})")
            else:
                factors.append(f"(s² + {-2 * r.real:.5g}s + {abs(r) ** 2:.5g})")
        out = []
        for f in dict.fromkeys(factors):
            k = factors.count(f)
            out.append(f + ("" if k == 1 else "²" if k == 2 else "³" if k == 3 else f"^{k}"))
        return "".join(out)

    num, den = part(g.zeros), part(g.poles)
    text = f"{g.gain:.5g}" + (f"·{num}" if num else "")
    return f"{text}/({den})" if den.count("(") > 1 else f"{text}/{den}" if den else text

"""The user's time limit: what is left of it for each stage, what it cut short.

Takes: SynthOptions.time_limit.  Returns: Budget, the Synthesis with the record.
"""

from __future__ import annotations

import math
import time
from dataclasses import replace

from .options import Synthesis

__all__ = ["Budget", "with_budget"]


def with_budget(result: Synthesis, budget: Budget, say) -> Synthesis:
    """The time limit in the result: every stage it cut short (design.json
    ``cut_short``), whether it was reached, and the log's last word on it."""
    extra = dict(result.design.extra)
    extra["time_limit_s"] = budget.seconds
    extra["cut_short"] = list(budget.cut)
    extra["time_limit_reached"] = bool(budget.cut)
    diagnosis = list(result.diagnosis)
    if budget.cut:
        say(f"time limit ({budget.seconds:g} s) reached: cut short: " + ", ".join(budget.cut)
            + "; the best design so far is the result (a longer --time-limit may do better)")
        if not result.report.certified:
            diagnosis.append(
                f"the time limit ({budget.seconds:g} s) decided this result: it cut short "
                + ", ".join(budget.cut) + "; with a longer --time-limit (0: none) the "
                "synthesizer goes on with them (every other budget is counted in work, so "
                "an unlimited run gives the same result on any machine)")
            extra["diagnosis"] = diagnosis
    return replace(result, design=replace(result.design, extra=extra), diagnosis=diagnosis)


# room kept within the time limit for writing the report and figures [share, s]
_WRITE_SHARE = 0.25


_WRITE_S = 30.0


class Budget:
    """The user's wall-time limit of one synthesis and the stages it cut short.

    The search stops early enough for what must follow it within the limit: the
    certificate of the best design (as long as the longest one measured in this
    run) and the report and figures the command line writes (``_WRITE_SHARE`` of
    the limit, at most ``_WRITE_S``)."""

    def __init__(self, seconds: float | None):
        self.t0 = time.perf_counter()
        self.limited = seconds is not None and seconds > 0
        self.deadline = self.t0 + seconds if self.limited else math.inf
        self.seconds = seconds
        self.cut: list[str] = []
        self.write = min(_WRITE_S, _WRITE_SHARE * seconds) if self.limited else 0.0
        self.check = 0.0

    def left(self) -> float:
        """Seconds the search may still spend (inf without a limit)."""
        return self.deadline - time.perf_counter() - self.write - self.check

    def checked(self, seconds: float) -> None:
        """A certificate took ``seconds``: the last one is kept that much room."""
        self.check = max(self.check, float(seconds))

    def spent(self, stage: str) -> bool:
        """True (and the stage is recorded as cut short) once the limit is reached."""
        if self.left() > 0:
            return False
        if stage not in self.cut:
            self.cut.append(stage)
        return True

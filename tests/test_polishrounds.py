"""The polish rounds' deferred dense checks (qftsynth.synthesis.polishrounds): a step
gone on from on the screen alone is checked when a result needs it, and one that
fails gives way to the step kept before it, or to the last dense-checked result.

The dense check is replaced by a table of verdicts per khf (what the logic decides
from), so that every fallback path is taken; the end-to-end polish with deferred
checks is exercised by the synthesis tests (tests/test_loopshape_search.py,
tests/test_mlsynthesis.py)."""

from types import SimpleNamespace

import numpy as np
import pytest

from qftsynth.lti.tf import ZPK
from qftsynth.synthesis import polishrounds as pr


def _pol(khf_db: float) -> SimpleNamespace:
    log10 = khf_db / 20.0
    return SimpleNamespace(zpk=ZPK(10 ** log10, np.zeros(0), np.array([-1.0])),
                           prefilter=None, log10_khf=log10, x=np.zeros(3))


def _report(certified: bool) -> SimpleNamespace:
    return SimpleNamespace(certified=certified, checks=(), spread=None, n_unstable=0)


@pytest.fixture
def verdicts(monkeypatch):
    """khf dB (rounded to 0.01) -> whether the dense check certifies it; the calls
    made, in order."""
    table: dict[float, bool] = {}
    calls: list[float] = []

    def check(problem, design, state, opts, with_f):
        khf = round(20 * np.log10(abs(design.controller_zpk.gain)), 2)
        calls.append(khf)
        return _report(table[khf]), False

    monkeypatch.setattr(pr, "polish_check", check)
    monkeypatch.setattr(pr, "spec_failures", lambda problem, rep, **kw:
                        [] if rep.certified else [("margin", 0.1, 10.0)])
    return table, calls


def _walk(*khf_db: float, last: tuple | None = None) -> pr._Walk:
    walk = pr._Walk(np.zeros(3), None)
    for k in khf_db:
        walk.keep((_pol(k), None))
    walk.last = last
    return walk


def _settle(walk, result):
    problem = SimpleNamespace(name="p")
    return pr._settled(problem, walk, result, SimpleNamespace(n_jobs=1), lambda s: None)


def test_a_deferred_step_that_holds_is_the_result(verdicts):
    table, calls = verdicts
    table.update({102.0: True, 101.5: True, 101.0: True})
    walk = _walk(102.0, 101.5, 101.0)
    pol, rep = _settle(walk, walk.kept)
    assert pol.log10_khf == pytest.approx(101.0 / 20) and rep.certified
    assert calls == [101.0]  # (only the one returned is checked)


def test_a_failing_deferred_step_gives_way_to_the_one_before(verdicts):
    table, calls = verdicts
    table.update({102.0: True, 101.5: False, 101.0: False})
    walk = _walk(102.0, 101.5, 101.0)
    pol, rep = _settle(walk, walk.kept)
    assert pol.log10_khf == pytest.approx(102.0 / 20) and rep.certified
    assert calls == [101.0, 101.5, 102.0]


def test_a_lower_certified_last_round_beats_an_earlier_step(verdicts):
    table, calls = verdicts
    table.update({102.0: True, 101.0: False})
    last = (_pol(101.4), _report(True))
    walk = _walk(102.0, 101.0, last=last)
    assert _settle(walk, walk.kept) is last
    assert calls == [101.0]  # (102 dB is above the certified last one: not checked)


def test_nothing_holds_gives_the_last_dense_checked_result(verdicts):
    table, _ = verdicts
    table.update({102.0: False, 101.0: False})
    last = (_pol(103.0), _report(False))
    walk = _walk(102.0, 101.0, last=last)
    assert _settle(walk, walk.kept) is last
    walk = _walk(102.0, 101.0)
    assert _settle(walk, walk.kept) is None


def test_a_checked_result_is_returned_as_it_is(verdicts):
    _, calls = verdicts
    walk = _walk(102.0)
    done = (_pol(100.0), _report(True))
    assert _settle(walk, done) is done
    assert _settle(walk, None) is None
    assert calls == []


def test_a_kept_step_with_its_check_stops_the_fallback(verdicts):
    table, calls = verdicts
    table.update({101.0: False})
    walk = pr._Walk(np.zeros(3), None)
    checked = (_pol(102.0), _report(True))
    walk.keep(checked)
    walk.keep((_pol(101.0), None))
    got = _settle(walk, walk.kept)
    assert got[0] is checked[0] and got[1] is checked[1]
    assert calls == [101.0]

"""The literature corpus (benchmarks/corpus/): every file loads, cites its source,
states a controller structure, and every hand design evaluates.

Fast checks only: no synthesis; hand designs are verified on the nominal plant
and the vertices of the parameter box at every tenth check frequency.
"""

from __future__ import annotations

import inspect
import math
import tomllib
from pathlib import Path

import numpy as np
import pytest

import qftsynth as qs
from qftsynth.model.plant import sample_parameters

CORPUS = Path(__file__).resolve().parents[1] / "benchmarks" / "corpus"
FILES = sorted(CORPUS.glob("*.toml"))

# Hand designs that hold on the full check (qftsynth check, recorded in each
# file's header); on a subset of its plants and frequencies they must hold too.
HOLDS = {
    ("toolbox_ex1_disturbance", "manual"),
    ("toolbox_ex2_tracking", "manual"),
    ("toolbox_ex4_classical", "manual"),
    ("toolbox_ex5_acc", "manual"),
    ("toolbox_ex10_pendulum", "manual"),
}


def _hand_designs():
    out = []
    for path in FILES:
        for hand in qs.load_spec(path).hand_designs:
            out.append(pytest.param(path, hand.name, id=f"{path.stem}:{hand.name}"))
    return out


def test_corpus_has_twenty_problems():
    assert len(FILES) >= 20


@pytest.mark.parametrize("path", FILES, ids=lambda p: p.stem)
def test_file_loads_cites_and_states_a_structure(path):
    problem = qs.load_spec(path)
    assert problem.name
    text = path.read_text()
    header = []
    for line in text.splitlines():
        if not line.startswith("#"):
            break
        header.append(line)
    assert header and header[0].startswith("# Source:"), "first line must cite the source"
    assert len(header) >= 3
    data = tomllib.loads(text)
    assert "controller" in data, "a [controller] table is required"
    assert problem.controller.n_zeros <= problem.controller.n_poles


@pytest.mark.parametrize("path,hand", _hand_designs())
def test_hand_design_evaluates(path, hand):
    problem = qs.load_spec(path)
    h = problem.hand_design(hand)
    design = qs.Design(h.controller, h.prefilter, problem=problem.name, name=h.name,
                       sampling_period=problem.digital.period if problem.digital else None)
    omega = np.union1d(problem.check_omega[::10], problem.design_omega)
    values = problem.plant.nominal_values()[None, :]
    if problem.plant.uncertain:
        values = np.vstack([values, sample_parameters(problem.plant.parameters, "vertices")])
    kwargs = {"omega": omega, "values": values, "time_domain": False}
    if "box_search" in inspect.signature(qs.verify).parameters:
        kwargs["box_search"] = False
    report = qs.verify(problem, design, **kwargs)
    assert len(report.checks) == len(problem.specs)
    for check in report.checks:
        assert not math.isnan(check.worst_excess_db)
    if (path.stem, hand) in HOLDS:
        assert report.certified, report.table()


_FAKE_G = {"gain": 1.0, "zeros": [], "poles": []}


def _bench_corpus():
    import importlib.util

    path = CORPUS.parent / "bench_corpus.py"
    spec = importlib.util.spec_from_file_location("bench_corpus", path)
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def test_best_known_takes_the_reference_of_the_box_the_run_searched(monkeypatch):
    """bench_corpus.best_known: a run in the widened box [1e-4, 3e4] (the default
    [1e-3, 3e3] a decade wider at each end, as the synthesizer widens it) is
    compared with the reference entry of that box, a default-box run with the
    default box's; a widened run with no reference of its box has none. Fake
    entries (no synthesis, no search); the maglev file has no hand designs."""
    bench = _bench_corpus()
    stem = "purohit_maglev_unstable"
    problem = qs.load_spec(CORPUS / f"{stem}.toml")
    structure = problem.controller.describe()
    default_box = list(problem.root_range)
    assert np.allclose(default_box, [1e-3, 3e3])
    wide_box = [default_box[0] / 10, default_box[1] * 10]

    def entry(khf_db, box):
        return {"certified": True, "structure": structure, "root_box": box,
                "khf_db": khf_db, "gain_at_floor": False, "n_unstable": 0,
                "worst_excess_db": {"stability": -0.1}, "controller": _FAKE_G,
                "prefilter": None}

    monkeypatch.setattr(bench, "holds_strictly", lambda problem, g, f, name: True)

    reference = {"problems": {stem: entry(90.0, default_box)},
                 "widened": {stem: {"1": entry(77.5, wide_box)}}}
    wide_run = {"root_box": wide_box, "khf_db": 78.0, "certified": True}
    default_run = {"root_box": default_box, "khf_db": 91.0, "certified": True}

    best, source = bench.best_known(stem, problem, reference, wide_run)
    assert best == 77.5 and "widened" in source
    assert bench.best_known(stem, problem, reference, default_run) == (90.0, "reference")
    assert bench.best_known(stem, problem, reference) == (90.0, "reference")
    # no reference of the widened box: none (the default box's does not compare)
    assert bench.best_known(stem, problem, {"problems": reference["problems"]},
                            wide_run) == (None, "")
    # a widened box's entry never serves a default-box run
    assert bench.best_known(stem, problem, {"widened": reference["widened"]},
                            default_run) == (None, "")
    # the row: a gap against the widened box's reference
    row = bench.row_text(stem, problem, {**wide_run, "structure": structure, "edge": [],
                                         "wall_s": 1.0}, best, source)
    # ... then the bound columns: none computed, "-" twice
    assert "[0.0001, 3e+04]*" in row and row.split()[-3:] == ["+0.50", "-", "-"]
    # a proven bound of 77.2 dB (finished) and one whose search did not finish (+)
    run = {**wide_run, "structure": structure, "edge": [], "wall_s": 1.0,
           "lower_bound_db": 77.2, "lower_bound": {"finished": True}}
    row = bench.row_text(stem, problem, run, best, source)
    assert row.split()[-3:] == ["+0.50", "77.20", "+0.80"]
    run["lower_bound"] = {"finished": False}
    assert bench.row_text(stem, problem, run, best, source).split()[-2:] == ["77.20+", "+0.80"]


def test_best_known_counts_only_designs_that_hold_strictly(monkeypatch):
    """bench_corpus.best_known: a reference entry counts with its own khf only when
    it holds strictly (certified, every stored worst excess <= 0, and the strict
    re-verification); one that holds only within tolerance_db, or fails, counts
    through its "strict" repair when that holds, labelled "reference, strict";
    else not at all. Fake entries; the strict verdict faked by G's gain (no
    synthesis, no verification)."""
    bench = _bench_corpus()
    stem = "purohit_maglev_unstable"
    problem = qs.load_spec(CORPUS / f"{stem}.toml")
    holding_gains = {1.0, 3.0}
    monkeypatch.setattr(bench, "holds_strictly",
                        lambda problem, g, f, name: float(g.gain) in holding_gains)

    def g(gain):
        return {**_FAKE_G, "gain": gain}

    def entry(worst, gain=1.0, certified=True, strict=None):
        e = {"certified": certified, "structure": problem.controller.describe(),
             "root_box": list(problem.root_range), "khf_db": 90.0, "gain_at_floor": False,
             "n_unstable": 0, "worst_excess_db": {"stability": -0.2, "tracking": worst},
             "controller": g(gain), "prefilter": None}
        if strict is not None:
            e["strict"] = strict
        return e

    def repair(khf_db, gain=3.0, holds=True, worst=-1e-6):
        return {"holds": holds, "khf_db": khf_db, "controller": g(gain), "prefilter": None,
                "worst_excess_db": {"stability": -0.2, "tracking": worst}}

    def best(e):
        return bench.best_known(stem, problem, {"problems": {stem: e}})

    # holds strictly: its own khf, even with a repair stored beside it
    assert best(entry(-1e-6, strict=repair(93.0))) == (90.0, "reference")
    # within the tolerance only (+3.3e-6 dB): the strict repair's khf
    assert best(entry(3.3e-6, strict=repair(93.19))) == (93.19, "reference, strict")
    # stored excesses <= 0 but the strict re-verification (box search) fails
    assert best(entry(-1e-6, gain=2.0, strict=repair(91.0))) == (91.0, "reference, strict")
    # an uncertified entry with a repair that holds
    assert best(entry(0.03, certified=False, strict=repair(95.0))) == \
        (95.0, "reference, strict")
    # no repair, or one that does not hold (by its flag, its stored excess, or the
    # strict re-verification): no best known
    assert best(entry(3.3e-6)) == (None, "")
    assert best(entry(3.3e-6, strict=repair(93.0, holds=False))) == (None, "")
    assert best(entry(3.3e-6, strict=repair(93.0, worst=2e-7))) == (None, "")
    assert best(entry(3.3e-6, strict=repair(93.0, gain=4.0))) == (None, "")


UNSEEN = CORPUS.parent / "unseen"


@pytest.mark.parametrize("path", sorted(UNSEEN.glob("*.toml")), ids=lambda p: p.stem)
def test_unseen_file_loads_says_its_class_and_has_a_reference(path):
    """benchmarks/unseen/: each file loads, states its class and a structure, and
    reference.json holds its reference search, made on the same structure and box."""
    import json

    problem = qs.load_spec(path)
    text = path.read_text()
    assert text.startswith("# Class:")
    assert "controller" in tomllib.loads(text)
    ref = json.loads((UNSEEN / "reference.json").read_text())["problems"][path.stem]
    assert ref["structure"] == problem.controller.describe()
    assert ref["root_box"] == pytest.approx(list(problem.root_range))

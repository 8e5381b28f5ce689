"""report.md as a reader sees it (qftsynth.io.report).

Its tables must render: a small parser of GitHub-flavoured markdown tables reads
every table of the report.md that ``qftsynth check`` writes and of the synthesis
report, for shipped examples (continuous, step targets, digital), and requires a
header, a delimiter row and rows of as many cells as the header, no cell holding
an unescaped ``|``. Small plant sets (3 points per parameter) keep it fast.
"""

from __future__ import annotations

import re
from pathlib import Path

import matplotlib

matplotlib.use("Agg")

import numpy as np  # noqa: E402
import pytest  # noqa: E402

import qftsynth as qs  # noqa: E402
from qftsynth.io.report import markdown_table, write_check_report, write_synthesis_report
from qftsynth.model.design import hand_design  # noqa: E402
from qftsynth.model.plant import sample_parameters  # noqa: E402
from qftsynth.synthesis.options import Synthesis  # noqa: E402

EXAMPLES = Path(__file__).resolve().parents[1] / "examples"

# -- a markdown table parser (GFM: a header row, a delimiter row, body rows) -------------

_DELIMITER = re.compile(r"^\|(\s*:?-{3,}:?\s*\|)+$")


def split_cells(line: str) -> list[str]:
    """The cells of one table row: split at every ``|`` not escaped by a backslash."""
    if not (line.startswith("|") and line.endswith("|")) or line.endswith("\\|"):
        raise AssertionError(f"a table row must start and end with an unescaped '|': {line!r}")
    parts = re.split(r"(?<!\\)\|", line)
    return [p.strip() for p in parts[1:-1]]


def parse_tables(md: str) -> list[dict]:
    """Every table of ``md``: {"line", "header", "rows"}; a block of lines starting
    with ``|`` that is not a well-formed table raises AssertionError, saying why."""
    lines = md.split("\n")
    tables = []
    i = 0
    while i < len(lines):
        if not lines[i].startswith("|"):
            i += 1
            continue
        j = i
        while j < len(lines) and lines[j].startswith("|"):
            j += 1
        block = lines[i:j]
        where = f"table at line {i + 1}"
        assert i == 0 or lines[i - 1].strip() == "", f"{where}: no blank line before it"
        assert j == len(lines) or lines[j].strip() == "", f"{where}: no blank line after it"
        assert len(block) >= 2, f"{where}: a header without a delimiter row"
        header = split_cells(block[0])
        assert _DELIMITER.match(block[1]), f"{where}: bad delimiter row {block[1]!r}"
        n_delim = block[1].count("|") - 1
        assert n_delim == len(header), f"{where}: {n_delim} delimiters, {len(header)} headers"
        rows = []
        for k, line in enumerate(block[2:], start=i + 3):
            cells = split_cells(line)
            assert len(cells) == len(header), (
                f"{where}, line {k}: {len(cells)} cells under {len(header)} headers: {line!r}")
            rows.append(cells)
        tables.append({"line": i + 1, "header": header, "rows": rows})
        i = j
    return tables


def test_parser_catches_an_unescaped_pipe_and_a_short_row():
    good = "text\n\n| a | b |\n|---|---|\n| \\|x\\| | 2 |\n"
    (t,) = parse_tables(good)
    assert t["header"] == ["a", "b"] and t["rows"] == [["\\|x\\|", "2"]]
    with pytest.raises(AssertionError, match="4 cells under 2"):
        parse_tables("| a | b |\n|---|---|\n| |x| | 2 |\n")
    with pytest.raises(AssertionError, match="1 cells under 2"):
        parse_tables("| a | b |\n|---|---|\n| 1 |\n")
    with pytest.raises(AssertionError, match="delimiter"):
        parse_tables("| a | b |\n| 1 | 2 |\n")


def test_markdown_table_escapes_and_counts():
    lines = markdown_table(("spec", "meaning"), [("s", "|L/(1+L)| <= W"), ("t", "a \\| b")])
    (t,) = parse_tables("\n".join(lines))
    assert t["rows"][0][1] == "\\|L/(1+L)\\| <= W"
    assert t["rows"][1][1] == "a \\| b"  # an escaped pipe is not escaped twice
    with pytest.raises(ValueError, match="3 cells under a header of 2"):
        markdown_table(("a", "b"), [(1, 2, 3)])


# -- the reports of shipped examples -------------------------------------------------------

def _case(spec: str, hand: str, rename: dict[str, str] | None = None):
    problem = qs.load_spec(EXAMPLES / spec)
    if rename:  # spec names as a user may write them
        from dataclasses import replace

        specs = tuple(replace(s, name=rename.get(s.name, s.name)) for s in problem.specs)
        problem = replace(problem, specs=specs)
    tpl = qs.templates(problem, sampling=qs.Sampling("grid", 3))
    bnd = qs.bounds(problem, tpl, n_phase=180)
    design = hand_design(problem, hand)
    report = qs.verify(problem, design, values=tpl.parameters, box_search=True)
    return problem, design, report, bnd, tpl


CASES = {
    "toolbox_1": ("toolbox_1.toml", "manual"),
    "fip_step": ("fip_step.toml", "paper_qft"),  # step targets; the family unstable
    "toolbox_2_digital": ("toolbox_2_digital.toml", "manual_tustin"),
}


@pytest.fixture(scope="module", params=sorted(CASES))
def case(request):
    return (request.param, *_case(*CASES[request.param]))


@pytest.fixture
def quick(monkeypatch):
    """The tables without the figures (tests/test_plots.py draws those) and with the
    hand designs of the synthesis report's comparison verified on a few plants."""
    import sys

    report_module = sys.modules["qftsynth.io.report"]
    verify_module = sys.modules["qftsynth.analysis.verify"]

    def no_figures(out, *args, **kwargs):
        return [out / "nichols.png", out / "step_responses.png"]

    real = verify_module.verify

    def few_plants(problem, design, **kwargs):
        if kwargs.get("values") is None:
            kwargs["values"] = sample_parameters(problem.plant.parameters, "vertices")
        return real(problem, design, **kwargs)

    monkeypatch.setattr(report_module, "save_figures", no_figures)
    monkeypatch.setattr(verify_module, "verify", few_plants)


def _synthesis(problem, design, report, bnd, tpl) -> Synthesis:
    """A synthesis result as run_synthesis returns it, with rounds of each kind."""
    names = [s.name for s in problem.specs]
    rounds = [{"round": 0, "frequencies": bnd.omega.size, "plants": tpl.n_plants,
               "stability_plants": 3, "starts": 8, "feasible": 0,
               "result": "no start met the bounds at the design frequencies"},
              {"round": 1, "frequencies": bnd.omega.size + 2, "plants": tpl.n_plants,
               "stability_plants": 3, "starts": 8, "feasible": 5, "khf": 1.5e4,
               "failures": [names[0], "tracking spread"]},
              {"round": 2, "frequencies": bnd.omega.size + 3, "plants": tpl.n_plants,
               "stability_plants": 3, "starts": 4, "feasible": 4, "khf": 1.2e4,
               "failures": []}]
    return Synthesis(design=design, report=report, structure=problem.controller,
                     rounds=rounds, timings={"templates": 0.4, "bounds": 1.2, "NLP": 3.3},
                     solver={"starts": 20, "feasible": 9, "iterations": 812},
                     diagnosis=[f"{names[0]} fails at |L| near 0 dB"],
                     bounds=bnd, templates=tpl)


def test_check_report_tables_parse(case, tmp_path, quick):
    name, problem, design, report, bnd, tpl = case
    write_check_report(tmp_path, problem, design, report, bnd, tpl)
    md = (tmp_path / "report.md").read_text()
    tables = parse_tables(md)
    specs = tables[0]
    assert specs["header"][:2] == ["spec", "meaning"]
    assert len(specs["rows"]) == len(report.checks) + len(report.step_checks)
    # the formulas keep their bars, escaped
    assert any("\\|" in row[1] for row in specs["rows"])
    assert any(t["header"][:2] == ["spec", "worst found (dB)"] for t in tables), name


def test_synthesis_report_tables_parse(case, tmp_path, quick):
    name, problem, design, report, bnd, tpl = case
    write_synthesis_report(tmp_path, problem, _synthesis(problem, design, report, bnd, tpl))
    md = (tmp_path / "report.md").read_text()
    tables = parse_tables(md)
    headers = [t["header"][0] for t in tables]
    assert headers.count("round") == 1 and headers.count("stage") == 1, headers
    rounds = next(t for t in tables if t["header"][0] == "round")
    assert len(rounds["rows"]) == 3
    if problem.hand_designs:
        assert "design" in headers


def test_spec_names_with_bars_stay_in_their_cells(tmp_path, quick):
    """A [[specs]] name may hold any character, '|' too."""
    problem, design, report, bnd, tpl = _case(
        "toolbox_1.toml", "manual", rename={"output_disturbance": "|S| <= W_s"})
    write_check_report(tmp_path, problem, design, report, bnd, tpl)
    md = (tmp_path / "report.md").read_text()
    for t in parse_tables(md):
        assert not any("|S|" in c for row in t["rows"] for c in row)
    assert "\\|S\\| <= W_s" in md
    assert np.all([len(r) == 6 for r in parse_tables(md)[0]["rows"]])


# -- notes only where their premise holds; windows where a time is infinite ------------------

def _step_problem(tmp_path, settling: float = 1.9):
    """toolbox-2 with step targets instead of its tracking models (the manual design's
    family: overshoot 4.9 %, 2 % settling 1.97 s, 10–90 % rise 0.62 s)."""
    text = (EXAMPLES / "toolbox_2.toml").read_text().replace(
        "upper = { num = [0.6584, 19.752], den = [1, 4, 19.752] }\n"
        "lower = { num = [120], den = [1, 17, 82, 120] }",
        f"step = {{ overshoot = 0.05, settling_time = {settling}, rise_time = 0.6 }}")
    assert "step = " in text
    spec = tmp_path / "toolbox_2_step.toml"
    spec.write_text(text)
    return qs.load_spec(spec)


@pytest.fixture(scope="module")
def step_case(tmp_path_factory):
    problem = _step_problem(tmp_path_factory.mktemp("step"))
    values = sample_parameters(problem.plant.parameters, "grid", 3)
    design = hand_design(problem, "manual")
    return problem, design, qs.verify(problem, design, values=values)


def _section(md: str, title: str) -> str:
    return md.split(f"## {title}")[1].split("\n## ")[0]


def test_a_time_that_is_infinite_names_its_window(step_case):
    from dataclasses import replace

    from qftsynth.io.report import markdown_report

    problem, design, report = step_case
    st = report.step
    settling = st.settling_time.copy()
    settling[1] = np.inf
    checks = tuple(replace(c, value=np.inf, worst_excess_db=np.inf, passed=False)
                   if c.kind == "step_settling_time" else c for c in report.step_checks)
    late = replace(report, step=replace(st, settling_time=settling), step_checks=checks)
    md = markdown_report(problem, design, late)
    window = f"not settled within the 0 … {st.t[-1]:.4g} s window"
    assert window in _section(md, "Step responses of the family")
    row = next(r for r in parse_tables(md)[0]["rows"] if r[0].endswith("settling time"))
    assert window in row[1] and "unstable" not in row[1]
    assert "inf s" not in md and "∞ (an unstable or unsettled loop)" not in md


def test_effort_note_only_where_its_premise_holds(step_case, tmp_path):
    """'|u| still growing … a plant zero at s = 0' for a plant with that zero only;
    for one without it the report says what is true: |u| is still changing."""
    from dataclasses import replace

    from qftsynth.io.report import markdown_report

    problem, design, report = step_case  # P = k·a/(s(s + a)): no zero at s = 0
    st = report.step
    ramp = st.curves_u + 5.0 * (st.t / st.t[-1])[None, :]  # still rising at the end
    md = markdown_report(problem, design, replace(report, step=replace(st, curves_u=ramp)))
    text = _section(md, "Step responses of the family")
    assert "|u| is still changing at the end of the 0 …" in text
    assert "zero at s = 0" not in md
    # the unmodified responses settle: no note about |u| at the end
    md = markdown_report(problem, design, report)
    assert "|u| is still" not in md

    # a plant with a zero at s = 0: P = k·s/(s² + a·s + 1), G = 1
    spec = tmp_path / "zero.toml"
    spec.write_text(
        'name = "zero-at-dc"\n[plant]\nnum = ["k", "0"]\nden = ["1", "a", "1"]\n'
        '[plant.parameters]\nk = { min = 1.0, max = 2.0 }\na = { min = 1.0, max = 2.0 }\n'
        '[frequencies]\ndesign = [0.1, 1, 10]\n[[specs]]\ntype = "tracking"\n'
        'step = { overshoot = 0.2, settling_time = 10.0 }\nband = [0, 10]\n'
        '[[hand_designs]]\nname = "unity"\ncontroller = { num = [1], den = [1] }\n')
    zp = qs.load_spec(spec)
    zd = hand_design(zp, "unity")
    zr = qs.verify(zp, zd, values=sample_parameters(zp.plant.parameters, "vertices"))
    zs = zr.step
    grow = np.tile(zs.t / zs.t[-1], (zs.curves_u.shape[0], 1))  # |u| largest at the end
    zr = replace(zr, step=replace(zs, curves_u=grow, final=np.ones_like(zs.final),
                                  u_bounded=True))
    text = _section(markdown_report(zp, zd, zr), "Step responses of the family")
    assert "|u| is still growing" in text and "plant zero at s = 0" in text


# -- in the user's terms -------------------------------------------------------------------

CODE_WORDS = ("clearance", "shares", "FAILS", "F-independent", "informational", "step_overshoot",
              "step_settling_time", "worst_excess_db", "max_pole_real", "inf s")


def test_reports_speak_the_users_terms(case, tmp_path, quick):
    """No code-language phrase in report.md; a failing verdict names every spec that
    fails, in the spec's own name and formula, and the unstable loops."""
    name, problem, design, report, bnd, tpl = case
    write_synthesis_report(tmp_path, problem, _synthesis(problem, design, report, bnd, tpl))
    md = (tmp_path / "report.md").read_text()
    for word in CODE_WORDS:
        assert word not in md, (name, word)
    assert not re.search(r"\bnan\b", md), name
    verdict = _section(md, "Verdict")
    assert ("**CERTIFIED**" in verdict) == report.certified
    if not report.certified:
        assert "What fails:" in verdict
        for c in report.checks:
            if not c.passed and not c.informational:
                assert f"spec '{c.spec}'" in verdict
        for c in report.step_checks:
            assert (f"step target '{c.spec}'" in verdict) == (not c.passed)
        if report.n_unstable:
            assert f"{report.n_unstable} of {report.n_plants} verified plants" in verdict


def test_derived_band_shown_for_information(step_case):
    """The tracking band derived from step targets: its row 'for information', a
    sentence under the table that the targets are the spec; its excess not in
    the verdict's failures."""
    from dataclasses import replace

    from qftsynth.io.report import markdown_report

    problem, design, report = step_case
    band = next(c for c in report.checks if c.kind == "tracking")
    assert band.informational  # (verify marks it: CONTRACT §6)
    failing = replace(band, passed=False, worst_excess_db=7.5)
    report = replace(report, checks=tuple(failing if c is band else c for c in report.checks))
    md = markdown_report(problem, design, report)
    row = next(r for r in parse_tables(md)[0]["rows"] if r[0] == band.spec)
    assert row[-1] == "for information"
    assert "The step targets are the spec" in md and "not part of the certificate" in md
    assert f"spec '{band.spec}'" not in _section(md, "Verdict")


def test_derived_band_spread_row_is_for_information(step_case):
    """Report.table (what synth and check print): with step targets the spread of the
    derived band is as informational as the band itself: never a bare NO beside a
    CERTIFIED verdict; without step targets a spread beyond the band reads NO."""
    from dataclasses import replace

    from qftsynth.analysis.certificate import TrackingSpread

    problem, design, report = step_case
    spread = report.spread
    if spread is None:
        spread = TrackingSpread(np.zeros(1), np.zeros(1), 0.0, 1.0, np.ones(1), np.ones(1),
                                np.zeros((2, 1), int))
    wide = replace(report, spread=replace(spread, worst_db=7.8))
    row = next(line for line in wide.table().splitlines() if line.startswith("(spread)"))
    assert row.endswith("no, for information"), row
    plain = replace(wide, checks=tuple(replace(c, informational=False) for c in wide.checks))
    row = next(line for line in plain.table().splitlines() if line.startswith("(spread)"))
    assert row.endswith("NO"), row


def test_box_conclusion_counts_what_the_certificate_counts(step_case):
    """The box section's conclusion: the derived band (for information) neither
    makes a failure nor hides one; a sentence says it is exceeded."""
    from qftsynth.io.report import box_section

    problem, design, _ = step_case
    values = sample_parameters(problem.plant.parameters, "grid", 3)
    report = qs.verify(problem, design, values=values, box_search=True)
    text = "\n".join(box_section(problem, report))
    band = next(c for c in report.box.specs if c.informational)
    failing = [c for c in (*report.box.specs, *report.box.steps) if not c.informational
               and not c.held]
    assert ("The samples already fail" in text) == bool(failing) and failing
    assert ("is exceeded; it is shown for information" in text) == (not band.held)
    assert "found what the samples did not show" not in text  # (they failed already)

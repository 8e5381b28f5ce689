"""The documentation kept in step with the code.

- every table and key the spec loader accepts appears in docs/spec.md, and
  every spec type, template method and controller sign;
- every complete spec in the docs and the README loads;
- every error message docs/spec.md quotes is the one the loader gives for
  that change of the complete example (rebuilt here, both ways);
- every python code block of docs/api.md and the README runs (small problems);
- every relative link of the docs and the README points to a file that exists.
"""

from __future__ import annotations

import re
from pathlib import Path

import matplotlib

matplotlib.use("Agg")

import pytest  # noqa: E402

import qftsynth as qs  # noqa: E402
from qftsynth.io import spec as spec_module  # noqa: E402
from qftsynth.model.problem import SPEC_TYPES  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
DOCS = ROOT / "docs"
SPEC_MD = DOCS / "spec.md"

# the complete example's plant, and the same plant in state space (x = [y, y'])
_TF = 'num = ["k"]\nden = ["1/p", "1", "0"]'
_SS_A = 'A = [[0, 1], [0, "-p"]]'
_SS_B = 'B = [[0], ["k*p"]]'
_SS = _SS_A + "\n" + _SS_B + "\nC = [[1, 0]]"

# (section of docs/spec.md's error list, what the user wrote, replace this, by this)
# applied to the complete example of docs/spec.md ("Every table at once")
_STAB = 'type = "stability"\nbound = 1.3'
_GEN = 'type = "general"\nA = 0\nB = { num = ["k"], den = ["1/p", 1, 0] }\nC = 1\n'
_GEN_D = 'D = { num = ["k"], den = ["1/p", 1, 0] }\n'

VARIANTS = [
    ("top level", 'name = "servo/full"', 'name = "servo-full"', 'name = "servo/full"'),
    ("top level", 'name = ""', 'name = "servo-full"', 'name = ""'),
    ("top level", "description = 3",
     'description = "DC-motor position servo, every table of the format"', "description = 3"),
    ("top level", "frequncies = 1  (a typo)", 'name = "servo-full"',
     'name = "servo-full"\nfrequncies = 1'),
    ("[plant]", "zeros = []  (in [plant])", 'den = ["1/p", "1", "0"]',
     'den = ["1/p", "1", "0"]\nzeros = []'),
    ("[plant]", "num = []", 'num = ["k"]', "num = []"),
    ("[plant]", 'num = ["k", "k", "k", "k"]', 'num = ["k"]', 'num = ["k", "k", "k", "k"]'),
    ("[plant]", 'num = [true]', 'num = ["k"]', "num = [true]"),
    ("[plant]", "delay = -0.1", 'delay = "T"', "delay = -0.1"),
    ("[plant]", 'delay = "T - 0.01"', 'delay = "T"', 'delay = "T - 0.01"'),
    ("[plant] in state space", 'A = [[0, 1], [0, "-p"]] beside num and den', _TF,
     _TF + '\nA = [[0, 1], [0, "-p"]]'),
    ("[plant] in state space", "A and B without C", _TF, _SS_A + "\n" + _SS_B),
    ("[plant] in state space", 'A = [[0, 1, 0], [0, "-p", 0]]', _TF,
     _SS.replace(_SS_A, 'A = [[0, 1, 0], [0, "-p", 0]]')),
    ("[plant] in state space", "A = []", _TF, _SS.replace(_SS_A, "A = []")),
    ("[plant] in state space", "A = [[0, 1], [0]]", _TF, _SS.replace(_SS_A, "A = [[0, 1], [0]]")),
    ("[plant] in state space", "A = [0, 1]", _TF, _SS.replace(_SS_A, "A = [0, 1]")),
    ("[plant] in state space", 'B = [[0, "k*p"]]', _TF, _SS.replace(_SS_B, 'B = [[0, "k*p"]]')),
    ("[plant] in state space", "C = [[1], [0]]", _TF,
     _SS.replace("C = [[1, 0]]", "C = [[1], [0]]")),
    ("[plant] in state space", "D = [[0, 0]]", _TF, _SS + "\nD = [[0, 0]]"),
    ("[plant] in state space", 'B = [[0], ["k*q"]]', _TF, _SS.replace(_SS_B, 'B = [[0], ["k*q"]]')),
    ("[plant] in state space", 'A = [[0, 1], [0, "-p/(k - 5)"]]', _TF,
     _SS.replace(_SS_A, 'A = [[0, 1], [0, "-p/(k - 5)"]]')),
    ("[plant] in state space", "B = [[0], [0]]", _TF, _SS.replace(_SS_B, "B = [[0], [0]]")),
    ("[plant] in state space", "(the state-space plant with a [sampling] table)",
     _TF + '\ndelay = "T"', _SS + '\ndelay = "T"\n\n[sampling]\nperiod = 0.001\n#'),
    ("expressions", 'num = ["kk"]', 'num = ["k"]', 'num = ["kk"]'),
    ("expressions", 'num = ["k^2"]', 'num = ["k"]', 'num = ["k^2"]'),
    ("expressions", 'num = ["sinh(k)"]', 'num = ["k"]', 'num = ["sinh(k)"]'),
    ("expressions", 'num = ["k/(p-10)"]', 'num = ["k"]', 'num = ["k/(p-10)"]'),
    ("[plant.let]", 'k = "2*p"', '# (none needed here; e.g. tau = "1/p")', 'k = "2*p"'),
    ("[plant.let]", 'tau = "1/(p - 5)"', '# (none needed here; e.g. tau = "1/p")',
     'tau = "1/(p - 5)"'),
    ("[plant.parameters]", "k = { min = 8.0, max = 2.0 }", "k = { min = 2.0, max = 8.0 }",
     "k = { min = 8.0, max = 2.0 }"),
    ("[plant.parameters]", "k = { nominal = 9.0, min = 2.0, max = 8.0 }",
     "k = { min = 2.0, max = 8.0 }", "k = { nominal = 9.0, min = 2.0, max = 8.0 }"),
    ("[plant.parameters]", "k = { min = 2.0 }", "k = { min = 2.0, max = 8.0 }",
     "k = { min = 2.0 }"),
    ("[plant.parameters]", "k = { min = 2.0, max = 8.0, nomial = 5.0 }",
     "k = { min = 2.0, max = 8.0 }", "k = { min = 2.0, max = 8.0, nomial = 5.0 }"),
    ("[plant.parameters]", "k = [2.0, 8.0]", "k = { min = 2.0, max = 8.0 }", "k = [2.0, 8.0]"),
    ("[plant.parameters]", "k = { min = 2.0, max = nan }", "k = { min = 2.0, max = 8.0 }",
     "k = { min = 2.0, max = nan }"),
    ("[templates]", 'method = "grids"', 'method = "grid"', 'method = "grids"'),
    ("[templates]", "points = 1", "points = 8", "points = 1"),
    ("[templates]", "points = 2.5", "points = 8", "points = 2.5"),
    ("[templates]", "points = 2000", "points = 8", "points = 2000"),
    ("[templates]", "points = 600", "points = 8", "points = 600"),
    ("[templates]", "seed = -1", "seed = 0", "seed = -1"),
    ("[frequencies]", "design = []", "design = [0.1, 0.5, 1, 5, 10, 50]", "design = []"),
    ("[frequencies]", "design = [0, 1, 10]", "design = [0.1, 0.5, 1, 5, 10, 50]",
     "design = [0, 1, 10]"),
    ("[frequencies]", "design = [0.1, 1, 1e15]", "design = [0.1, 0.5, 1, 5, 10, 50]",
     "design = [0.1, 1, 1e15]"),
    ("[frequencies]", "check = { min = 500.0, max = 0.01 }",
     "check = { min = 0.01, max = 500.0, points = 2000 }", "check = { min = 500.0, max = 0.01 }"),
    ("[frequencies]", "check = { min = 0.01 }",
     "check = { min = 0.01, max = 500.0, points = 2000 }", "check = { min = 0.01 }"),
    ("[frequencies]", "check = { min = 0.01, max = 500.0, points = 300000 }",
     "check = { min = 0.01, max = 500.0, points = 2000 }",
     "check = { min = 0.01, max = 500.0, points = 300000 }"),
    ("[frequencies]", "check = { min = 0.01, max = 500.0, n = 100 }",
     "check = { min = 0.01, max = 500.0, points = 2000 }",
     "check = { min = 0.01, max = 500.0, n = 100 }"),
    ("[[specs]]", 'type = "stabilty"', 'type = "stability"\nbound = 1.3',
     'type = "stabilty"\nbound = 1.3'),
    ("[[specs]]", "(no type)", 'type = "stability"\nbound = 1.3', "bound = 1.3"),
    ("[[specs]]", "bound = 0.8  (stability)", 'type = "stability"\nbound = 1.3',
     'type = "stability"\nbound = 0.8'),
    ("[[specs]]", "(no bound)", 'type = "stability"\nbound = 1.3', 'type = "stability"'),
    ("[[specs]]", "upper = 2  (in a stability spec)", 'type = "stability"\nbound = 1.3',
     'type = "stability"\nbound = 1.3\nupper = 2'),
    ("[[specs]]", "band = [5.0, 1.0]", "band = [0.0, 5.0]", "band = [5.0, 1.0]"),
    ("[[specs]]", "band = [-1.0, 5.0]", "band = [0.0, 5.0]", "band = [-1.0, 5.0]"),
    ("[[specs]]", "band = 5.0", "band = [0.0, 5.0]", "band = 5.0"),
    ("[[specs]]", 'band = [0.0, "5"]', "band = [0.0, 5.0]", 'band = [0.0, "5"]'),
    ("[[specs]]", "bnad = [0.0, 5.0]", "band = [0.0, 5.0]", "bnad = [0.0, 5.0]"),
    ("[[specs]]", "(no lower in the tracking spec)",
     "lower = { gain = 24, zeros = [], poles = [-2, -3, -4] }\n", ""),
    ("[[specs]]", "step = { overshoot = 0.1, settling_time = 2.0 }  (beside upper and lower)",
     "lower = { gain = 24, zeros = [], poles = [-2, -3, -4] }\n",
     "lower = { gain = 24, zeros = [], poles = [-2, -3, -4] }\n"
     "step = { overshoot = 0.1, settling_time = 2.0 }\n"),
    ("[[specs]]", "step = { overshoot = 10, settling_time = 2.0 }",
     "upper = { num = [12.5, 25], den = [1, 6, 25] }\n"
     "lower = { gain = 24, zeros = [], poles = [-2, -3, -4] }\n",
     "step = { overshoot = 10, settling_time = 2.0 }\n"),
    ("[[specs]]", "step = { overshoot = 0.1, settling = 2.0 }",
     "upper = { num = [12.5, 25], den = [1, 6, 25] }\n"
     "lower = { gain = 24, zeros = [], poles = [-2, -3, -4] }\n",
     "step = { overshoot = 0.1, settling = 2.0 }\n"),
    ("[[specs]]", "step = { overshoot = 0.1, settling_time = 2.0, rise_time = 2.5 }",
     "upper = { num = [12.5, 25], den = [1, 6, 25] }\n"
     "lower = { gain = 24, zeros = [], poles = [-2, -3, -4] }\n",
     "step = { overshoot = 0.1, settling_time = 2.0, rise_time = 2.5 }\n"),
    ("[[specs]]", "step = { overshoot = 0.1, settling_time = 2.0, settling_band = 5 }",
     "upper = { num = [12.5, 25], den = [1, 6, 25] }\n"
     "lower = { gain = 24, zeros = [], poles = [-2, -3, -4] }\n",
     "step = { overshoot = 0.1, settling_time = 2.0, settling_band = 5 }\n"),
    ("[[specs]]", "upper = { gain = 0.1, zeros = [], poles = [-1, -1, -1, -1] }",
     "upper = { num = [12.5, 25], den = [1, 6, 25] }",
     "upper = { gain = 0.1, zeros = [], poles = [-1, -1, -1, -1] }"),
    ("[[specs]]", "bound = { num = [1, 0, 0], den = [1, 1] }  (no band)",
     "bound = { num = [1, 0], den = [1, 1] }\nband = [0.0, 1.0]",
     "bound = { num = [1, 0, 0], den = [1, 1] }"),
    ("margins and general specs", "(margins with neither key)", _STAB, 'type = "margins"'),
    ("margins and general specs", "gain_margin_db = -6.0", _STAB,
     'type = "margins"\ngain_margin_db = -6.0'),
    ("margins and general specs", "phase_margin_deg = 180", _STAB,
     'type = "margins"\nphase_margin_deg = 180'),
    ("margins and general specs", "phase_margin_deg = 95", _STAB,
     'type = "margins"\nphase_margin_deg = 95'),
    ("margins and general specs", "(general without D)", _STAB, _GEN + "bound = 1.3"),
    ("margins and general specs", 'A = "q*k"', _STAB,
     _GEN.replace("A = 0", 'A = "q*k"') + _GEN_D + "bound = 1.3"),
    ("margins and general specs", "C = 0 and D = 0", _STAB,
     _GEN.replace("C = 1", "C = 0") + "D = 0\nbound = 1.3"),
    ("margins and general specs", 'A = { num = [1], den = ["k - 2"] }', _STAB,
     _GEN.replace("A = 0", 'A = { num = [1], den = ["k - 2"] }') + "D = 1\nbound = 1.3"),
    ("transfer functions", "upper = { num = [12.5, 25], dne = [1, 6, 25] }",
     "upper = { num = [12.5, 25], den = [1, 6, 25] }",
     "upper = { num = [12.5, 25], dne = [1, 6, 25] }"),
    ("transfer functions", "upper = { num = [12.5, 25] }",
     "upper = { num = [12.5, 25], den = [1, 6, 25] }", "upper = { num = [12.5, 25] }"),
    ("transfer functions", "upper = { num = [12.5, 25], den = [0, 0] }",
     "upper = { num = [12.5, 25], den = [1, 6, 25] }",
     "upper = { num = [12.5, 25], den = [0, 0] }"),
    ("transfer functions", "upper = { num = [12.5, 25], den = [1, 6, 25], gain = 1 }",
     "upper = { num = [12.5, 25], den = [1, 6, 25] }",
     "upper = { num = [12.5, 25], den = [1, 6, 25], gain = 1 }"),
    ("transfer functions", 'upper = { num = ["k", 25], den = [1, 6, 25] }',
     "upper = { num = [12.5, 25], den = [1, 6, 25] }",
     'upper = { num = ["k", 25], den = [1, 6, 25] }'),
    ("transfer functions", "lower = { zeros = [], poles = [-2, -3, -4] }",
     "lower = { gain = 24, zeros = [], poles = [-2, -3, -4] }",
     "lower = { zeros = [], poles = [-2, -3, -4] }"),
    ("transfer functions", 'lower = { gain = 24, poles = ["-2+1j", -3] }',
     "lower = { gain = 24, zeros = [], poles = [-2, -3, -4] }",
     'lower = { gain = 24, poles = ["-2+1j", -3] }'),
    ("transfer functions", 'lower = { gain = 24, poles = ["-2+1i", "-2-1i"] }',
     "lower = { gain = 24, zeros = [], poles = [-2, -3, -4] }",
     'lower = { gain = 24, poles = ["-2+1i", "-2-1i"] }'),
    ("transfer functions", "lower = [24, -2]",
     "lower = { gain = 24, zeros = [], poles = [-2, -3, -4] }", "lower = [24, -2]"),
    ("transfer functions", "bound = inf", "bound = 0.5\n", "bound = inf\n"),
    ("[controller]", "real_zeros = 3", "real_zeros = 1\nreal_poles = 1\ncomplex_zeros",
     "real_zeros = 3\nreal_poles = 1\ncomplex_zeros"),
    ("[controller]", "real_poles = 13", "real_zeros = 1\nreal_poles = 1\ncomplex_zeros",
     "real_zeros = 1\nreal_poles = 13\ncomplex_zeros"),
    ("[controller]", "real_zeros = -1", "real_zeros = 1\nreal_poles = 1\ncomplex_zeros",
     "real_zeros = -1\nreal_poles = 1\ncomplex_zeros"),
    ("[controller]", "real_zeros = 1.5", "real_zeros = 1\nreal_poles = 1\ncomplex_zeros",
     "real_zeros = 1.5\nreal_poles = 1\ncomplex_zeros"),
    ("[controller]", "sign = 2", 'sign = "auto"', "sign = 2"),
    ("[controller]", "max_order = 0", "max_order = 3", "max_order = 0"),
    ("[controller]", "max_ordr = 3", "max_order = 3", "max_ordr = 3"),
    ("[controller]", "root_range = [100.0, 0.1]", "max_order = 3",
     "max_order = 3\nroot_range = [100.0, 0.1]"),
    ("[prefilter]", "real_zeros = 3  (in [prefilter])", "[prefilter]\nreal_zeros = 0",
     "[prefilter]\nreal_zeros = 3"),
    ("[prefilter]", "real_zero = 0", "[prefilter]\nreal_zeros = 0", "[prefilter]\nreal_zero = 0"),
    ("[[hand_designs]]", "gain = 3  (in a hand design)", 'name = "lead"',
     'name = "lead"\ngain = 3'),
    ("[[hand_designs]]", "(no controller)",
     "controller = { gain = 40, zeros = [-3], poles = [-30] }\n", ""),
    ("[[hand_designs]]", "prefilter = { num = [1, 0], den = [1] }",
     'prefilter = { num = [1], den = ["1/6", 1] }', "prefilter = { num = [1, 0], den = [1] }"),
    ("[[hand_designs]]", 'two hand designs named "lead"', '[[hand_designs]]\nname = "lead"',
     '[[hand_designs]]\nname = "lead"\ncontroller = 1\n[[hand_designs]]\nname = "lead"'),
    ("[verification]", "points = 1", "points = 12\nrandom", "points = 1\nrandom"),
    ("[verification]", "points = 600", "points = 12\nrandom", "points = 600\nrandom"),
    ("[verification]", "random = -5", "random = 2000", "random = -5"),
    ("[verification]", "random = 300000", "random = 2000", "random = 300000"),
    ("[verification]", "tolerance_db = 0.5", "tolerance_db = 0.001", "tolerance_db = 0.5"),
    ("[verification]", "tolerance = 0.001", "tolerance_db = 0.001", "tolerance = 0.001"),
    ("TOML itself", "points = 8 written twice", "points = 8", "points = 8\npoints = 9"),
    ("TOML itself", "design = [0.1, 0.5  (unclosed)", "design = [0.1, 0.5, 1, 5, 10, 50]",
     "design = [0.1, 0.5"),
    ("TOML itself", "seed = 99999999999999999999", "seed = 0\n",
     "seed = 99999999999999999999\n"),
]


def _blocks(path: Path, lang: str) -> list[str]:
    return re.findall(rf"```{lang}\n(.*?)```", path.read_text(), flags=re.S)


def complete_example() -> str:
    found = [b for b in _blocks(SPEC_MD, "toml") if 'name = "servo-full"' in b]
    assert len(found) == 1, "docs/spec.md must hold the complete example once"
    return found[0]


def variant_messages() -> list[tuple[str, str, str]]:
    """(section, what was written, the loader's message) for every VARIANT."""
    base = complete_example()
    out = []
    for section, shown, old, new in VARIANTS:
        assert old in base, f"the complete example no longer contains {old!r}"
        try:
            qs.loads_spec(base.replace(old, new, 1), file="spec.toml")
        except qs.SpecError as exc:
            out.append((section, shown, str(exc)))
        else:
            raise AssertionError(f"{shown!r} loads without error")
    return out


def error_section() -> str:
    """The markdown of docs/spec.md's error list (python tests/test_docs.py prints it)."""
    lines = []
    section = None
    for sec, shown, message in variant_messages():
        if sec != section:
            if section is not None:
                lines += ["```", ""]
            lines += [f"### {sec}", "", "```text"]
            section = sec
        lines += [shown, f"  → {message}"]
    lines += ["```"]
    return "\n".join(lines)


# -- the reference covers the loader -------------------------------------------------

def _accepted_keys() -> dict[str, set[str]]:
    """Every key set of the loader (module-level ``_*_KEYS``), new ones included."""
    out = {}
    for name, value in vars(spec_module).items():
        if not name.endswith("_KEYS"):
            continue
        if isinstance(value, dict):
            for kind, keys in value.items():
                out[f"{name}[{kind}]"] = set(keys)
        elif isinstance(value, set | frozenset):
            out[name] = set(value)
    return out


def test_every_accepted_key_is_documented():
    text = SPEC_MD.read_text()
    keys = _accepted_keys()
    assert len(keys) >= 12  # the loader's tables; a rename would empty this
    # a key as `key`, a table as `[key]` or `[[key]]`
    missing = sorted({k for ks in keys.values() for k in ks
                      if not any(f"`{form}`" in text for form in (k, f"[{k}]", f"[[{k}]]"))})
    assert not missing, f"keys the loader accepts but docs/spec.md does not name: {missing}"


def test_every_table_and_choice_is_documented():
    text = SPEC_MD.read_text()
    tables = ["[plant]", "[plant.parameters]", "[plant.let]", "[templates]", "[frequencies]",
              "[[specs]]", "[controller]", "[prefilter]", "[[hand_designs]]", "[verification]"]
    top = spec_module._TOP_KEYS
    for t in tables:
        assert f"`{t}`" in text, t
        assert t.strip("[]").split(".")[0] in top
    for kind in SPEC_TYPES:
        assert f"`{kind}`" in text, kind
    for method in ("grid", "vertices", "edges", "random"):
        assert f'`"{method}"`' in text, method
    for sign in ('"auto"', "1", "-1"):
        assert f"`{sign}`" in text


def _first_statement(block: str) -> str:
    lines = [x.strip() for x in block.splitlines()]
    return next((x for x in lines if x and not x.startswith("#")), "")


def test_complete_specs_in_the_docs_load():
    blocks = []
    for path in [ROOT / "README.md", *DOCS.glob("*.md")]:
        # a complete spec starts with its name (a fragment with a table first)
        blocks += [(path.name, b) for b in _blocks(path, "toml")
                   if _first_statement(b).startswith("name = ")]
    assert len(blocks) >= 3
    for where, block in blocks:
        problem = qs.loads_spec(block, file=where)
        assert problem.name


def test_quoted_error_messages_are_the_loaders():
    text = SPEC_MD.read_text()
    produced = variant_messages()
    missing = [m for _, _, m in produced if f"  → {m}\n" not in text]
    assert not missing, ("docs/spec.md does not quote these messages (run `python "
                         f"tests/test_docs.py` for the section): {missing}")
    quoted = re.findall(r"^  → (.*)$", text, flags=re.M)
    stale = sorted(set(quoted) - {m for _, _, m in produced})
    assert not stale, f"docs/spec.md quotes messages the loader no longer gives: {stale}"


def test_malformed_corpus_messages_name_file_and_place():
    # the corpus of tests/malformed gives one located message each (docs promise it)
    for path in sorted((ROOT / "tests" / "malformed").glob("*.toml")):
        with pytest.raises(qs.SpecError) as info:
            qs.load_spec(path)
        assert str(info.value).startswith(str(path))


# -- the examples run ----------------------------------------------------------------

def _python_blocks() -> list[tuple[str, str]]:
    out = []
    for path in (ROOT / "README.md", DOCS / "api.md"):
        out += [(path.name, b) for b in _blocks(path, "python")]
    return out


def test_python_examples_run(monkeypatch, tmp_path):
    blocks = _python_blocks()
    assert len(blocks) >= 4
    # run where a reader runs them (the repository's root), writing into a scratch copy
    (tmp_path / "examples").symlink_to(ROOT / "examples")
    monkeypatch.chdir(tmp_path)
    namespace: dict = {}
    for where, code in blocks:
        # the blocks of one page build on each other, as a reader runs them
        try:
            exec(compile(code, f"{where} block", "exec"), namespace)
        except Exception as exc:
            raise AssertionError(f"a python block of {where} fails: {exc!r}\n{code}") from exc


def test_every_public_name_is_in_the_api_page():
    text = (DOCS / "api.md").read_text()
    missing = [n for n in qs.__all__ if f"`{n}`" not in text]
    assert not missing, f"qftsynth.__all__ names docs/api.md does not mention: {missing}"


def test_relative_links_resolve():
    pages = [ROOT / "README.md", *DOCS.glob("*.md")]
    bad = []
    for page in pages:
        for target in re.findall(r"\]\(([^)#\s]+)(?:#[^)]*)?\)", page.read_text()):
            if re.match(r"[a-z]+://", target):
                continue
            if not (page.parent / target).exists():
                bad.append(f"{page.name}: {target}")
    assert not bad, bad


if __name__ == "__main__":
    print(error_section())

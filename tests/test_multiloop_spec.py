"""Multi-loop spec files (CONTRACT §8, qftsynth.io.multispec) and `qftsynth check` of
multi-loop hand designs: what loads, the one-line errors for bad input (the file,
the table — an array entry counted from 1 — and the key, and what was expected),
design.json round trips, and the command's exit statuses on the published designs
(the QFT Toolbox's examples 15, 7 and 8) and on a perturbed one."""

from __future__ import annotations

import json
import re
from pathlib import Path

import numpy as np
import pytest

import qftsynth as qs
from qftsynth.cli import main
from qftsynth.io import multispec
from qftsynth.model.design import MultiDesign
from qftsynth.model.mimo import StateSpaceMatrixPlant, TransferMatrixPlant
from qftsynth.model.multiloop import MultiLoopProblem

ROOT = Path(__file__).resolve().parents[1]
EXAMPLES = ROOT / "examples"

BASE = """
name = "two-by-two"
[plant]
num = [[["a"], ["1"]],
       [["1"], ["8"]]]
den = ["1", "0.03*a", "10"]
[plant.parameters]
a = { min = 6.0, max = 8.0 }
[frequencies]
design = [0.1, 1, 10]
[verification]
points = 3
random = 4
[[specs]]
type = "output_disturbance"
entries = "diagonal"
bound = 1.8
[[specs]]
type = "output_disturbance"
entries = "off_diagonal"
bound = { num = [0.005, 0], den = [1] }
band = [0.0, 10.0]
[[controller]]
integrators = 1
[[controller]]
integrators = 1
[[hand_designs]]
name = "pi"
controllers = [{ gain = 20, zeros = [-1], poles = [0, -50] },
               { gain = 20, zeros = [-1], poles = [0, -50] }]
"""

CASCADE = """
name = "cascade"
[plant]
num = [["k"], ["k"]]
den = [["1"], ["1", "a + b", "a*b"]]
[plant.parameters]
k = { min = 1.0, max = 10.0 }
a = { min = 1.0, max = 5.0 }
b = 20.0
[cascade]
inner = 1
[frequencies]
design = [1, 10, 100]
[[specs]]
type = "stability"
loop = "outer"
bound = 1.2
[[controller]]
real_poles = 1
[[controller]]
real_poles = 2
"""


def load(text: str):
    return qs.loads_spec(text, file="ml.toml")


def error(text: str) -> str:
    with pytest.raises(qs.SpecError) as info:
        load(text)
    message = str(info.value)
    assert message.startswith("ml.toml"), message
    return message


def test_the_base_specs_load():
    p = load(BASE)
    assert isinstance(p, MultiLoopProblem) and p.n_loops == 2 and p.cascade is None
    assert isinstance(p.plant, TransferMatrixPlant) and p.plant.shape == (2, 2)
    assert [s.entries for s in p.specs] == [((0, 0), (1, 1)), ((0, 1), (1, 0))]
    assert [s.name for s in p.specs] == ["output_disturbance#1", "output_disturbance#2"]
    assert p.controllers[0].integrators == 1 and p.loop_order is None
    c = load(CASCADE)
    assert c.cascade.inner == 0 and c.plant.shape == (2, 1) and c.loop_labels == ("outer",
                                                                                  "inner")
    assert c.specs[0].loop == "outer" and c.specs[0].matrix == "T:outer"


def test_the_examples_load():
    ex15 = qs.load_spec(EXAMPLES / "qftex15.toml")
    assert ex15.loop_order == (0, 1) and len(ex15.hand_designs[0].controllers) == 2
    g1 = ex15.hand_designs[0].controllers[0]
    # the published roots (multiloop-problems.md §1): poles 0, −37.04, −301.7, −257.8 ± 35.9j
    assert np.allclose(np.sort(np.abs(g1.poles)), np.sort(np.abs(
        [0, -37.04, -301.7, -257.8 + 35.9j, -257.8 - 35.9j])), rtol=2e-3, atol=1e-6)
    assert 20 * np.log10(g1.gain) == pytest.approx(126.25, abs=0.01)
    cas = qs.load_spec(EXAMPLES / "toolbox_cascade.toml")
    assert [h.name for h in cas.hand_designs] == ["example7", "example8"]
    assert cas.loop_order == (1, 0) and cas.specs[0].other == "open"


def test_plant_forms():
    per_entry = BASE.replace('den = ["1", "0.03*a", "10"]',
                             'den = [[["1", "2"], ["1", "3"]], [["1", "3"], ["1", "2"]]]\n'
                             'delay = [[0, "0.01*a"], [0.02, 0]]')
    p = load(per_entry)
    assert p.plant.delays(np.array([[7.0]]))[0].tolist() == [[0, 0.07], [0.02, 0]]
    ss = BASE.replace('num = [[["a"], ["1"]],\n       [["1"], ["8"]]]\n'
                      'den = ["1", "0.03*a", "10"]',
                      'A = [[-1, 0], [0, "-a"]]\nB = [[1, 0], [0, 1]]\nC = [[1, 1], [0, 2]]')
    p = load(ss)
    assert isinstance(p.plant, StateSpaceMatrixPlant) and p.plant.shape == (2, 2)
    assert np.allclose(p.plant.response(np.array([[6.0]]), np.array([0.0]))[0, 0],
                       [[1, 1 / 6], [0, 2 / 6]])


# (what the user wrote, the text replaced, by this, fragments of the message)
ERRORS = [
    ("non-square plant", 'num = [[["a"], ["1"]],\n       [["1"], ["8"]]]',
     'num = [[["a"], ["1"], ["1"]],\n       [["1"], ["8"], ["1"]]]',
     ("[plant]", "key 'num'", "2×3", "square")),
    ("ragged rows", 'num = [[["a"], ["1"]],\n       [["1"], ["8"]]]',
     'num = [[["a"], ["1"]],\n       [["1"]]]', ("[plant]", "key 'num'", "row 2 has 1")),
    ("a coefficient that is a table", '[["1"], ["8"]]]', '[["1"], [{ x = 1 }]]]',
     ("[plant]", "key 'num'", "entry (2, 2)", "coefficient 0")),
    ("den of the wrong shape", 'den = ["1", "0.03*a", "10"]', 'den = [[["1", "1"]]]',
     ("[plant]", "key 'den'", "1×1", "common denominator")),
    ("an unknown name in an entry", '[["1"], ["8"]]]', '[["1"], ["8*q"]]]',
     ("[plant]", "entry (2, 2)", "'q'")),
    ("an improper entry", '[["1"], ["8"]]]', '[["1"], ["8", "1", "1", "1"]]]',
     ("[plant]", "entry (2, 2)", "improper")),
    ("entries out of range", 'entries = "off_diagonal"', "entries = [[1, 3]]",
     ("[[specs]] #2 (output_disturbance)", "key 'entries'", "[1, 3]", "2×2")),
    ("entries misspelt", 'entries = "off_diagonal"', 'entries = "offdiagonal"',
     ("[[specs]] #2", "key 'entries'", "off_diagonal")),
    ("a 0-based entry", 'entries = "off_diagonal"', "entries = [[0, 1]]",
     ("[[specs]] #2", "key 'entries'", "from 1")),
    ("loop on a MIMO spec", 'entries = "diagonal"', 'loop = "inner"',
     ("[[specs]] #1 (output_disturbance)", "key 'loop'", "entries")),
    ("tracking off the diagonal", 'type = "output_disturbance"\nentries = "off_diagonal"\n'
     'bound = { num = [0.005, 0], den = [1] }',
     'type = "tracking"\nentries = "all"\nupper = 1.1\nlower = { num = [1], den = [1, 1] }',
     ("[[specs]] #2 (tracking)", "key 'entries'", "coupling")),
    ("coupling on the diagonal", 'type = "output_disturbance"\nentries = "off_diagonal"',
     'type = "coupling"\nentries = "diagonal"', ("[[specs]] #2 (coupling)", "off-diagonal")),
    ("a general spec", 'type = "output_disturbance"\nentries = "off_diagonal"',
     'type = "general"', ("[[specs]] #2", "key 'type'", "single loops")),
    ("a typo in a key", 'entries = "diagonal"', 'entires = "diagonal"',
     ("[[specs]] #1", "entires", "did you mean 'entries'")),
    ("three controllers for two loops", "[[controller]]\nintegrators = 1\n[[hand",
     "[[controller]]\nintegrators = 1\n[[controller]]\n[[hand",
     ("[controller]", "3 [[controller]] tables for 2 loops")),
    ("one [controller] table", "[[controller]]\nintegrators = 1\n[[controller]]\n"
     "integrators = 1\n", "[controller]\nintegrators = 1\n",
     ("[controller]", "one [[controller]] table per loop")),
    ("a bad count in the second controller", "[[controller]]\nintegrators = 1\n[[hand",
     "[[controller]]\nintegrators = -1\n[[hand",
     ("[[controller]] #2", "key 'integrators'", ">= 0")),
    ("one controller in a hand design",
     "               { gain = 20, zeros = [-1], poles = [0, -50] }]", "]",
     ("[[hand_designs]] #1", "key 'controllers'", "1 transfer functions, expected 2")),
    ("an improper hand controller", "poles = [0, -50] }]", "poles = [] }]",
     ("[[hand_designs]] #1", "key 'controllers'", "#2 is improper")),
    ("controller in a hand design", "controllers = [", "controller = 1\ncontrollers = [",
     ("[[hand_designs]] #1", "key 'controller'", "'controllers'")),
    ("loop order of the wrong loops", "[[hand_designs]]", "[loops]\norder = [1, 3]\n"
     "[[hand_designs]]", ("[loops]", "key 'order'", "[1, 2]")),
    ("a sampling table", "[[hand_designs]]", "[sampling]\nperiod = 0.01\n[[hand_designs]]",
     ("unknown key", "sampling")),
]

CASCADE_ERRORS = [
    ("a cascade plant of three rows", 'num = [["k"], ["k"]]\nden = [["1"], ["1", "a + b", '
     '"a*b"]]', 'num = [["k"], ["k"], ["k"]]\nden = ["1", "1"]',
     ("[plant]", "key 'num'", "column of two", "3×1")),
    ("a cascade plant of two columns", 'num = [["k"], ["k"]]\nden = [["1"], ["1", "a + b", '
     '"a*b"]]', 'num = [[["k"], ["1"]], [["k"], ["1"]]]\nden = ["1", "1"]',
     ("[plant]", "column of two", "2×2")),
    ("entries in a cascade", 'loop = "outer"', 'loop = "outer"\nentries = "diagonal"',
     ("[[specs]] #1 (stability)", "key 'entries'", "outer output")),
    ("stability without its loop", 'loop = "outer"\n', "",
     ("[[specs]] #1 (stability)", "key 'loop'", "inner")),
    ("a misspelt loop", 'loop = "outer"', 'loop = "outter"',
     ("[[specs]] #1", "key 'loop'", "\"inner\" or \"outer\"")),
    ("a bad other_loop", 'loop = "outer"', 'loop = "outer"\nother_loop = "half"',
     ("[[specs]] #1", "key 'other_loop'", "open")),
    ("inner out of range", "inner = 1", "inner = 3", ("[cascade]", "key 'inner'", "1 or 2")),
    ("coupling in a cascade", 'type = "stability"\nloop = "outer"', 'type = "coupling"',
     ("[[specs]] #1 (coupling)", "coupling is for plant matrices")),
    ("one controller for a cascade", "[[controller]]\nreal_poles = 2\n", "",
     ("[controller]", "1 [[controller]] tables for 2 loops", "g1 (outer)")),
]


@pytest.mark.parametrize("shown, old, new, fragments", ERRORS, ids=[e[0] for e in ERRORS])
def test_errors_name_the_key(shown, old, new, fragments):
    assert old in BASE, old
    message = error(BASE.replace(old, new, 1))
    for f in fragments:
        assert f in message, (f, message)


@pytest.mark.parametrize("shown, old, new, fragments", CASCADE_ERRORS,
                         ids=[e[0] for e in CASCADE_ERRORS])
def test_cascade_errors_name_the_key(shown, old, new, fragments):
    assert old in CASCADE, old
    message = error(CASCADE.replace(old, new, 1))
    for f in fragments:
        assert f in message, (f, message)


def test_the_multiloop_keys_are_documented():
    text = (ROOT / "docs" / "spec.md").read_text()
    keys = set(multispec.MULTI_TOP_KEYS) | multispec.LOOPS_KEYS | multispec.CASCADE_KEYS | \
        multispec.MULTI_HAND_KEYS
    for ks in multispec.MULTI_SPEC_KEYS.values():
        keys |= ks
    missing = sorted(k for k in keys if not any(f"`{f}`" in text
                                                for f in (k, f"[{k}]", f"[[{k}]]")))
    assert not missing, missing
    for word in ("coupling", "diagonal", "off_diagonal", "all", "inner", "outer", "open"):
        assert f'"{word}"' in text or f"`{word}`" in text, word


def _several_channels(plant: dict) -> bool:
    """The plant has more than one input or output, read off its own keys (a num whose
    entries are lists of coefficient lists, or B / C with more than one column / row)."""
    num = plant.get("num")
    if isinstance(num, list) and num and isinstance(num[0], list):
        return True
    b, c = plant.get("B"), plant.get("C")
    return bool(b and len(b[0]) > 1) or bool(c and len(c) > 1)


def test_siso_specs_are_not_multiloop():
    seen = set()
    for path in sorted(EXAMPLES.glob("*.toml")):
        doc = __import__("tomllib").loads(path.read_text())
        expected = _several_channels(doc.get("plant", {}))
        assert multispec.is_multiloop(doc) == expected, path.name
        if expected:
            seen.add(path.stem)
    assert {"qftex15", "toolbox_cascade"} <= seen


# -- the command line ------------------------------------------------------------------

def _small(path: Path, tmp_path: Path, extra: str = "") -> Path:
    """The example with a small verification set (the test's time), written beside."""
    text = path.read_text() + "\n[verification]\npoints = 3\nrandom = 10\n" + extra
    out = tmp_path / path.name
    out.write_text(text)
    return out


def test_check_certifies_the_published_designs(tmp_path, capsys):
    spec = _small(EXAMPLES / "qftex15.toml", tmp_path)
    assert main(["check", str(spec), "--hand", "toolbox", "--out", str(tmp_path / "o")]) == 0
    out = capsys.readouterr().out
    assert "CERTIFIED" in out and "NOT CERTIFIED" not in out
    assert "loop 1 126.25 dB, loop 2 115.69 dB (sum 241.94 dB)" in out
    files = sorted(p.name for p in (tmp_path / "o").iterdir())
    assert {"report.md", "check.json", "nichols_loop1.png", "nichols_loop2.png",
            "closed_loop_s.png", "steps_r.png", "steps_d_out.png", "steps_d_in.png"} <= \
        set(files)
    md = (tmp_path / "o" / "report.md").read_text()
    assert "**CERTIFIED**" in md and "| interaction | s12 |" in md
    # check.json is a design.json: check --design reads it back
    assert main(["check", str(spec), "--design", str(tmp_path / "o" / "check.json")]) == 0
    data = json.loads((tmp_path / "o" / "check.json").read_text())
    assert data["format"] == "qftsynth.design/1" and len(data["controllers"]) == 2
    cascade = _small(EXAMPLES / "toolbox_cascade.toml", tmp_path)
    for hand in ("example7", "example8"):
        assert main(["check", str(cascade), "--hand", hand]) == 0


def test_check_rejects_a_perturbed_design(tmp_path, capsys):
    spec = _small(EXAMPLES / "qftex15.toml", tmp_path)
    design = qs.load_design(_write_hand(spec, tmp_path))
    g1, g2 = design.controllers
    weak = MultiDesign((g1, type(g2)(0.7 * g2.gain, g2.zeros, g2.poles)), name="weak")
    path = tmp_path / "weak.json"
    weak.save(path)
    assert main(["check", str(spec), "--design", str(path)]) == 1
    out = capsys.readouterr().out
    row = next(line for line in out.splitlines() if line.startswith("sensitivity") and
               "s22" in line)
    assert re.search(r"\+1\.8\d\d\s+0\.001\s+NO", row), row  # the entry, its excess, where
    assert "NOT CERTIFIED" in out


def _write_hand(spec: Path, tmp_path: Path) -> Path:
    problem = qs.load_spec(spec)
    from qftsynth.model.design import multiloop_hand_design

    path = tmp_path / "toolbox.json"
    multiloop_hand_design(problem, "toolbox").save(path)
    return path


def test_check_bad_input(tmp_path, capsys):
    spec = _small(EXAMPLES / "qftex15.toml", tmp_path)
    siso = tmp_path / "siso.json"
    qs.Design(qs.ZPK.constant(1.0), name="one").save(siso)
    assert main(["check", str(spec), "--design", str(siso)]) == 2
    assert "'controllers'" in capsys.readouterr().err
    assert main(["check", str(spec), "--hand", "nobody"]) == 2
    assert "no hand design named 'nobody'" in capsys.readouterr().err
    multi = _write_hand(spec, tmp_path)
    assert main(["check", str(EXAMPLES / "toolbox_1.toml"), "--design", str(multi)]) == 2
    assert "multi-loop design" in capsys.readouterr().err
    # synth of a multi-loop spec works (tests/test_mlsynthesis.py); --start is single-loop
    assert main(["synth", str(spec), "--start", str(multi), "--out", str(tmp_path / "s")]) == 2
    assert "--start is for single-loop problems" in capsys.readouterr().err
    assert not (tmp_path / "s").exists()

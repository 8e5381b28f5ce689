"""The MATLAB script of a design (qftsynth.io.export): its numbers read back are the
design's roots and gains, bit for bit; sampled designs carry their period; the
command line writes it beside design.json.

The reader below is independent of the writer: it parses the script as MATLAB
would read ``zpk([...], [...], k[, T])`` (``;``-separated column vectors,
``a+bi`` complex literals).
"""

from __future__ import annotations

import json
import re
import shutil
import subprocess
from pathlib import Path

import numpy as np
import pytest

import qftsynth as qs
from qftsynth.cli import main
from qftsynth.lti.tf import ZPK
from qftsynth.model.design import hand_design

EXAMPLES = Path(__file__).resolve().parents[1] / "examples"


def _matlab_number(text: str) -> complex:
    text = text.strip()
    return complex(text[:-1] + "j") if text.endswith("i") else complex(float(text), 0.0)


def _vector(text: str) -> np.ndarray:
    body = text.strip()
    assert body.startswith("[") and body.endswith("]"), body
    body = body[1:-1].strip()
    return np.array([_matlab_number(x) for x in body.split(";")] if body else [], complex)


def read_zpk(script: str, name: str) -> tuple[np.ndarray, np.ndarray, float, float | None]:
    """(zeros, poles, gain, period or None) of ``<name> = zpk(...)`` in the script."""
    m = re.search(rf"^{name} = zpk\((\[[^\]]*\]), (\[[^\]]*\]), ([^,)]+)(?:, (\w+))?\);$",
                  script, flags=re.M)
    assert m, f"no {name} = zpk(...) line in\n{script}"
    period = None
    if m.group(4) is not None:
        t = re.search(rf"^{m.group(4)} = ([^;]+);$", script, flags=re.M)
        assert t, f"{m.group(4)} is not defined"
        period = float(t.group(1))
    return _vector(m.group(1)), _vector(m.group(2)), float(m.group(3)), period


def _same_roots(script_roots: np.ndarray, zpk_roots: np.ndarray) -> None:
    ordered = ZPK(1.0, zpk_roots).to_dict()["zeros"]
    expected = np.array([complex(re, im) for re, im in ordered], complex)
    assert script_roots.size == expected.size
    assert np.array_equal(script_roots, expected)  # exactly: repr round-trips


def test_continuous_design_reads_back_exactly():
    problem = qs.load_spec(EXAMPLES / "toolbox_2.toml")
    design = hand_design(problem, "manual")
    script = qs.matlab_script(design)
    z, p, k, t = read_zpk(script, "G_zpk")
    _same_roots(z, design.controller_zpk.zeros)
    _same_roots(p, design.controller_zpk.poles)
    assert k == design.controller_zpk.gain and t is None
    fz, fp, fk, ft = read_zpk(script, "F_zpk")
    _same_roots(fz, design.prefilter_zpk.zeros)
    _same_roots(fp, design.prefilter_zpk.poles)
    assert fk == design.prefilter_zpk.gain and ft is None
    assert "G = tf(G_zpk);" in script and "F = tf(F_zpk);" in script
    assert "problem 'toolbox-2'" in script and "certified: not verified" in script
    assert f"khf = {design.high_frequency_gain:.6g}" in script
    # the script's G is the design's G at a few frequencies (an independent evaluation)
    s = 1j * np.array([0.1, 3.0, 200.0])
    mine = k * np.prod(s[:, None] - z[None, :], axis=1) / np.prod(s[:, None] - p[None, :],
                                                                   axis=1)
    assert np.allclose(mine, design.controller_zpk(s), rtol=1e-13)


def test_conjugate_pairs_are_written_exactly_conjugate():
    g = ZPK(2.5, ["-1+2j", "-1-2j", -3.0], [0.0, "-0.1+7.25j", "-0.1-7.25j"])
    z, p, _, _ = read_zpk(qs.matlab_script(qs.Design(g, None, problem="x")), "G_zpk")
    for roots in (z, p):
        upper = roots[roots.imag > 0]
        lower = roots[roots.imag < 0]
        assert np.array_equal(np.sort_complex(np.conj(upper)), np.sort_complex(lower))


def test_sampled_design_has_its_period():
    problem = qs.load_spec(EXAMPLES / "toolbox_2_digital.toml")
    design = hand_design(problem, problem.hand_designs[0].name)
    script = qs.matlab_script(design)
    z, p, k, t = read_zpk(script, "G_zpk")
    assert t == design.sampling_period == problem.digital.period
    _same_roots(z, design.controller_zpk.zeros)
    _same_roots(p, design.controller_zpk.poles)
    assert k == design.controller_zpk.gain
    assert read_zpk(script, "F_zpk")[3] == t
    assert "z-plane roots" in script and "|G(-1)|" in script


def test_no_prefilter_and_the_certificate(tmp_path):
    design = qs.Design(ZPK(4.0, [-1.0], [-10.0]), None, problem="p", name="mine",
                       extra={"certified": True})
    script = qs.matlab_script(design, "other-name")
    assert re.search(r"^F = \[\];", script, flags=re.M)
    assert "certified: true" in script and "problem 'other-name'" in script

    class _Report:
        certified = False

    path = qs.write_matlab(design, tmp_path / "design.m", report=_Report())
    assert "certified: false" in path.read_text()
    assert read_zpk(path.read_text(), "G_zpk")[2] == 4.0


def test_check_out_writes_design_m(tmp_path, capsys):
    out = tmp_path / "out"
    assert main(["check", str(EXAMPLES / "toolbox_1.toml"), "--hand", "manual",
                 "--out", str(out)]) == 0
    err = capsys.readouterr().err
    script = (out / "design.m").read_text()
    problem = qs.load_spec(EXAMPLES / "toolbox_1.toml")
    design = hand_design(problem, "manual")
    z, p, k, _ = read_zpk(script, "G_zpk")
    _same_roots(z, design.controller_zpk.zeros)
    _same_roots(p, design.controller_zpk.poles)
    assert k == design.controller_zpk.gain and "certified: true" in script
    n_files = len([f for f in out.iterdir() if f.is_file()])
    assert f"wrote {n_files} files" in err


def test_design_json_and_design_m_agree(tmp_path, capsys):
    """What check --out writes as check.json (the design.json form) and design.m hold
    the same controller."""
    out = tmp_path / "out"
    assert main(["check", str(EXAMPLES / "toolbox_2.toml"), "--hand", "manual",
                 "--out", str(out)]) in (0, 1)
    capsys.readouterr()
    data = json.loads((out / "check.json").read_text())
    script = (out / "design.m").read_text()
    for key, name in (("controller", "G_zpk"), ("prefilter", "F_zpk")):
        z, p, k, _ = read_zpk(script, name)
        assert k == data[key]["gain"]
        assert np.array_equal(np.sort_complex(z), np.sort_complex(
            np.array([complex(*r) for r in data[key]["zeros"]], complex)))
        assert np.array_equal(np.sort_complex(p), np.sort_complex(
            np.array([complex(*r) for r in data[key]["poles"]], complex)))


@pytest.mark.skipif(shutil.which("octave-cli") is None, reason="Octave is not installed")
def test_octave_runs_the_script(tmp_path):
    """Where Octave and its control package are installed, the script runs and its
    G has the design's zeros (not required elsewhere)."""
    probe = subprocess.run(["octave-cli", "--no-gui", "--eval", "pkg load control"],
                           capture_output=True, text=True, timeout=120)
    if probe.returncode != 0:
        pytest.skip("Octave's control package is not installed")
    g = ZPK(3.0, [-1.0, "-2+5j", "-2-5j"], [0.0, -20.0, -30.0, -40.0])
    qs.write_matlab(qs.Design(g, ZPK(2.0, [], [-2.0]), problem="p"), tmp_path / "design.m")
    proc = subprocess.run(["octave-cli", "--no-gui", "--eval",
                           "pkg load control; design; [z, p, k] = zpkdata(G, 'v'); "
                           "printf('%.12g %.12g\\n', [real(z) imag(z)]'); "
                           "printf('k %.12g\\n', k); disp(class(F))"],
                          cwd=tmp_path, capture_output=True, text=True, timeout=120)
    assert "k 3" in proc.stdout, proc.stdout + proc.stderr
    got = [complex(*map(float, line.split())) for line in proc.stdout.splitlines()
           if len(line.split()) == 2 and line.split()[0] != "k"]
    assert np.allclose(np.sort_complex(np.array(got)), np.sort_complex(g.zeros), atol=1e-9)
    assert "tf" in proc.stdout

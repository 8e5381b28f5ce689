"""The commands of CONTRACT §3 on the shipped examples."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from qftsynth.cli import main

EXAMPLES = Path(__file__).resolve().parents[1] / "examples"


def test_check_toolbox1_manual_exit0_and_report(tmp_path, capsys):
    out = tmp_path / "out"
    code = main(["check", str(EXAMPLES / "toolbox_1.toml"), "--hand", "manual",
                 "--out", str(out)])
    text = capsys.readouterr().out
    assert code == 0
    assert "CERTIFIED" in text and "NOT CERTIFIED" not in text
    assert "stability" in text and "0 of" in text
    md = (out / "report.md").read_text()
    assert "CERTIFIED" in md
    for name in ("nichols.png", "templates.png", "closed_loop_stability.png"):
        assert (out / name).stat().st_size > 1000
    data = json.loads((out / "check.json").read_text())
    assert data["certified"] is True
    assert {c["spec"] for c in data["checks"]} == {"stability", "output_disturbance",
                                                    "input_disturbance"}


def test_check_toolbox2_manual_exit0(capsys):
    assert main(["check", str(EXAMPLES / "toolbox_2.toml"), "--hand", "manual"]) == 0


def test_check_fip_paper_exit1_family_unstable(capsys):
    code = main(["check", str(EXAMPLES / "fip_paper.toml"), "--hand", "paper_qft"])
    text = capsys.readouterr().out
    assert code == 1
    assert "NOT CERTIFIED" in text
    assert "unstable" in text


def test_check_design_file_round_trip(tmp_path, capsys):
    design = {"format": "qftsynth.design/1", "problem": "toolbox-1",
              "controller": {"gain": 5.5053e5, "zeros": [[-42.0, 0.0]],
                             "poles": [[-123.5, 213.9], [-123.5, -213.9]]},
              "prefilter": None}
    path = tmp_path / "design.json"
    path.write_text(json.dumps(design))
    code = main(["check", str(EXAMPLES / "toolbox_1.toml"), "--design", str(path)])
    assert code in (0, 1)
    assert "stability" in capsys.readouterr().out


def test_bounds_command_writes_files(tmp_path, capsys):
    out = tmp_path / "b"
    assert main(["bounds", str(EXAMPLES / "toolbox_1.toml"), "--out", str(out)]) == 0
    data = json.loads((out / "bounds.json").read_text())
    assert data["omega"] == [0.1, 5.0, 10.0, 100.0]
    assert len(data["phase_deg"]) == 360
    assert (out / "bounds.npz").exists() and (out / "nichols.png").exists()


@pytest.mark.parametrize("argv", [
    ["check", "missing.toml", "--hand", "manual"],
    ["check", str(EXAMPLES / "toolbox_1.toml"), "--hand", "nosuch"],
    ["check", str(EXAMPLES / "toolbox_1.toml"), "--design", "nosuch.json"],
    ["bounds", str(EXAMPLES / "toolbox_1.toml"), "--phase-step", "7"],
])
def test_bad_input_exit2_nothing_written(tmp_path, capsys, argv):
    out = tmp_path / "never"
    code = main([*argv, "--out", str(out)])
    err = capsys.readouterr().err
    assert code == 2
    assert "Traceback" not in err and "error" in err
    assert not out.exists()


SMALL = """
name = "first-order"
[plant]
num = ["k"]
den = ["1", "a"]
[plant.parameters]
k = { min = 1.0, max = 3.0 }
a = { min = 0.5, max = 1.5 }
[templates]
points = 5
[frequencies]
design = [0.1, 1.0, 10.0]
[[specs]]
type = "stability"
bound = 1.3
[[specs]]
type = "output_disturbance"
bound = 0.1
band = [0.0, 1.0]
[controller]
real_zeros = 1
real_poles = 2
"""


def test_synth_writes_certified_design_and_check_agrees(tmp_path, capsys):
    spec = tmp_path / "small.toml"
    spec.write_text(SMALL)
    out = tmp_path / "out"
    code = main(["synth", str(spec), "--out", str(out), "--seed", "1", "--starts", "4",
                 "--jobs", "1"])
    captured = capsys.readouterr()
    text = captured.out
    assert code == 0, text
    # G and F for MATLAB beside design.json, counted among the files written
    script = (out / "design.m").read_text()
    assert "G_zpk = zpk(" in script and "certified: true" in script
    assert f"wrote {len([f for f in out.iterdir() if f.is_file()])} files" in captured.err
    data = json.loads((out / "design.json").read_text())
    assert data["format"] == "qftsynth.design/1" and data["certified"] is True
    assert data["high_frequency_gain"] == pytest.approx(data["controller"]["gain"])
    md = (out / "report.md").read_text()
    assert "Synthesis" in md and "Wall time per stage" in md
    assert (out / "nichols.png").exists()
    # the independent check of the written design agrees
    assert main(["check", str(spec), "--design", str(out / "design.json")]) == 0


def test_synth_time_limit_ends_with_a_design_and_says_what_was_cut(tmp_path, capsys):
    spec = tmp_path / "small.toml"
    spec.write_text(SMALL)
    out = tmp_path / "out"
    # 0.01 s: only the first bound round runs (it always does), the rest is cut short
    code = main(["synth", str(spec), "--out", str(out), "--time-limit", "0.01"])
    text = capsys.readouterr().out
    assert code in (0, 1), text
    assert "time limit (0.01 s) reached; cut short:" in text
    data = json.loads((out / "design.json").read_text())
    assert data["cut_short"] and data["time_limit_s"] == pytest.approx(0.01)
    assert data["controller"]["gain"] != 1.0  # a searched G, not a placeholder


@pytest.mark.parametrize("value", ["-1", "nan", "inf"])
def test_synth_time_limit_bad_values(tmp_path, capsys, value):
    spec = tmp_path / "small.toml"
    spec.write_text(SMALL)
    assert main(["synth", str(spec), "--time-limit", value]) == 2
    assert "--time-limit" in capsys.readouterr().err


# -- version and help (issue 26 item 7) -------------------------------------------

def test_version_prints_the_installed_version(capsys):
    from importlib.metadata import version

    assert main(["--version"]) == 0
    assert capsys.readouterr().out.strip() == f"qftsynth {version('qftsynth')}"


def test_version_from_the_console_entry_point():
    import subprocess
    import sys

    proc = subprocess.run([sys.executable, "-m", "qftsynth", "--version"],
                          capture_output=True, text=True, timeout=60)
    assert proc.returncode == 0 and proc.stdout.startswith("qftsynth ")


_EXIT_ROWS = {"synth": ("0  a certified", "1  none certified", "2  bad input"),
              "check": ("0  every spec holds", "1  any spec fails", "2  bad input"),
              "bounds": ("0  the templates", "2  bad input")}


def _help(argv: list[str], capsys) -> str:
    assert main([*argv, "--help"]) == 0
    return capsys.readouterr().out


@pytest.mark.parametrize("command", ["synth", "check", "bounds"])
def test_help_lists_exit_statuses_defaults_and_docs(command, capsys):
    from qftsynth.cli import _parser

    text = _help([command], capsys)
    tail = text[text.index("exit status:"):]
    for row in _EXIT_ROWS[command]:
        assert row in tail, row
    if command == "bounds":  # bounds has no status 1
        assert "\n  1  " not in tail
    assert "docs: docs/cli.md, docs/spec.md" in tail
    for path in ("docs/cli.md", "docs/spec.md"):
        assert (EXAMPLES.parent / path).exists()
    sub = next(a for a in _parser()._actions if a.dest == "command").choices[command]
    options = [a for a in sub._actions if a.option_strings and a.dest != "help"]
    assert len(options) >= 3
    for action in options:
        assert "(default: " in action.help, action.option_strings
        if action.default is not None:  # the stated default is the real one
            assert f"(default: {action.default:g})" in action.help % {"default":
                                                                       action.default}


def test_top_level_help_lists_every_command_and_the_docs(capsys):
    text = _help([], capsys)
    tail = text[text.index("exit status:"):]
    for command, rows in _EXIT_ROWS.items():
        assert f"{command}:" in tail
        for row in rows:
            assert row in tail
    assert "docs: docs/cli.md, docs/spec.md" in tail
    assert "--version" in text


# -- check's step line states the window where a figure is infinite -----------------

SLOW = """
name = "slow-loop"
[plant]
num = ["k"]
den = ["1", "a"]
[plant.parameters]
k = { min = 1.0, max = 2.0 }
a = { min = 1.0, max = 2.0 }
[templates]
points = 3
[frequencies]
design = [0.1, 1.0, 10.0]
[verification]
points = 3
random = 0
[[specs]]
type = "stability"
bound = 1.3
[[specs]]
type = "tracking"
step = { overshoot = 0.1, settling_time = 3.0 }
[controller]
integrators = 1
[[hand_designs]]
name = "sluggish"
controller = { gain = 0.001, zeros = [], poles = [0] }
prefilter = 1
"""


def test_check_says_not_settled_within_the_window(tmp_path, capsys):
    """G = 0.001/s: closed-loop poles near −0.001 k, no response settles in the
    simulated window; check prints the window, never "inf s"."""
    spec = tmp_path / "slow.toml"
    spec.write_text(SLOW)
    assert main(["check", str(spec), "--hand", "sluggish"]) == 1
    out = capsys.readouterr().out
    line = next(x for x in out.splitlines() if x.startswith("step responses:"))
    assert "inf" not in line
    assert "2 % settling: 10 of 10 responses not settled within the 0 … " in line
    assert line.split("the 0 … ")[1].split(" s window")[0]  # the window's end, in s


def test_step_line_mixed_and_unbounded():
    import numpy as np

    from qftsynth.analysis.certificate import StepSummary
    from qftsynth.cli import _step_line

    t = np.linspace(0.0, 12.0, 5)
    st = StepSummary(t=t, overshoot_pct=np.array([1.0, 2.0]),
                     settling_time=np.array([3.5, np.inf]), peak_u=np.array([np.inf] * 2),
                     u_end=np.full(2, np.nan), final=np.ones(2), curves_y=np.zeros((0, 5)),
                     curves_u=np.zeros((0, 5)), nominal_overshoot_pct=1.0,
                     nominal_settling_time=3.5, nominal_peak_u=np.inf, u_bounded=False,
                     settling_band=0.02)
    line = _step_line(st)
    assert "1 of 2 responses not settled within the 0 … 12 s window (the others by 3.5 s)" \
        in line
    assert "peak |u| unbounded" in line and "inf" not in line


def test_synth_start_passes_the_design_to_the_synthesizer(tmp_path, monkeypatch, capsys):
    """``--start FILE`` hands the loaded design to SynthOptions.start (the run itself is
    stopped at once: what the synthesizer does with it is tested in its own module)."""
    import qftsynth.synthesis.run as synth_module
    from qftsynth.model.design import load_design

    if "start" not in synth_module.SynthOptions.__dataclass_fields__:
        pytest.skip("SynthOptions has no start field yet")
    spec = tmp_path / "small.toml"
    spec.write_text(SMALL)
    start = tmp_path / "earlier.json"
    start.write_text(json.dumps({
        "format": "qftsynth.design/1", "problem": "another", "name": "earlier",
        "controller": {"gain": 12.0, "zeros": [[-0.5, 0.0]], "poles": [[-8.0, 0.0],
                                                                      [-30.0, 0.0]]},
        "prefilter": None}))
    seen = {}

    def fake(problem, *, options=None, progress=None):
        seen["options"] = options
        raise KeyboardInterrupt

    monkeypatch.setattr(synth_module, "run_synthesis", fake)
    out = tmp_path / "out"
    assert main(["synth", str(spec), "--start", str(start), "--out", str(out),
                 "--jobs", "1"]) == 130
    err = capsys.readouterr().err
    assert "made for problem 'another'" in err
    given = seen["options"].start
    want = load_design(start)
    assert given.name == "earlier" and given.controller_zpk.gain == 12.0
    assert np.array_equal(given.controller_zpk.poles, want.controller_zpk.poles)
    assert not out.exists()

"""benchmarks/constraints.txt, the versions the README's and docs' figures are
measured with: it parses as bench_corpus reads it, pins every dependency of
pyproject.toml that changes results, and each pin lies within pyproject's range
(so that ``pip install -e . -c benchmarks/constraints.txt`` can resolve).

Reference: pyproject.toml's own requirement strings, read by ``packaging`` (as pip
reads them).
"""

from __future__ import annotations

import sys
import tomllib
from pathlib import Path

from packaging.requirements import Requirement
from packaging.version import Version

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "benchmarks"))
from bench_corpus import CONSTRAINTS, environment_lines, pinned_versions  # noqa: E402

# the dependencies whose version can move a search's result (numerics and solvers);
# matplotlib draws figures only
RESULT_CHANGING = {"numpy", "scipy", "control", "casadi", "cvxpy", "clarabel", "joblib",
                   "threadpoolctl"}


def _requirements() -> dict[str, Requirement]:
    deps = tomllib.loads((ROOT / "pyproject.toml").read_text())["project"]["dependencies"]
    reqs = [Requirement(d.split("#", 1)[0].strip()) for d in deps]
    return {r.name.lower(): r for r in reqs}


def test_constraints_pin_every_result_changing_dependency_within_its_range():
    pins = pinned_versions(CONSTRAINTS)
    reqs = _requirements()
    assert RESULT_CHANGING <= set(reqs), "pyproject lost a dependency this test names"
    missing = RESULT_CHANGING - set(pins)
    assert not missing, f"benchmarks/constraints.txt pins no version of {sorted(missing)}"
    for name in RESULT_CHANGING:
        assert reqs[name].specifier.contains(Version(pins[name]), prereleases=True), \
            f"{name}=={pins[name]} is outside pyproject's {reqs[name]}"


def test_pins_are_exact_versions(tmp_path):
    for name, version in pinned_versions(CONSTRAINTS).items():
        Version(version)  # (raises on anything but a version)
        assert name == name.lower()
    bad = tmp_path / "constraints.txt"
    bad.write_text("numpy>=2\n")
    try:
        pinned_versions(bad)
    except ValueError as exc:
        assert "name==version" in str(exc)
    else:
        raise AssertionError("a range was read as a pin")


def test_environment_lines_state_python_and_every_pinned_package():
    lines = environment_lines()
    assert lines[0].startswith("environment: Python ")
    for name in pinned_versions(CONSTRAINTS):
        assert name in lines[0] or name in lines[1], name

"""What the multi-loop synthesis tests share: the small problems they synthesize and
the fast options they synthesize them with."""

from __future__ import annotations

import tomllib

from qftsynth.synthesis.options import SynthOptions

# (no time limit: the results then do not depend on how busy the machine is)
FAST = SynthOptions(time_limit=None, global_points=256, n_starts=1, hops=1, polish_rounds=2,
                    max_rounds=4, n_jobs=1)


def small_spec(name: str, num: str, *, a_range: tuple[float, float] = (1.0, 2.0),
               interaction_gain: float = 1.0, extra: str = "") -> str:
    """A small multi-loop spec: p_ij = num_ij/(s + 1) (``num`` a TOML matrix of
    coefficient lists, one uncertain parameter a), 3 template and 26 verification
    plants, |s_ii| ≤ 2, |s_ij| ≤ |interaction_gain·s/(s + 1)| up to 1 rad/s, an
    integrator per loop; ``extra`` appended (more tables)."""
    n = len(tomllib.loads(f"x = {num}")["x"])  # one loop per output
    return f"""
name = "{name}"
[plant]
num = {num}
den = ["1", "1"]
[plant.parameters]
a = {{ min = {a_range[0]}, max = {a_range[1]} }}
[templates]
points = 3
[verification]
points = 5
random = 20
[frequencies]
design = [0.1, 1, 10]
[[specs]]
type = "output_disturbance"
name = "margin"
bound = 2.0
[[specs]]
type = "output_disturbance"
name = "interaction"
entries = "off_diagonal"
bound = {{ num = [{interaction_gain:g}, 0], den = [1, 1] }}
band = [0.0, 1.0]
""" + "[[controller]]\nintegrators = 1\n" * n + extra

"""Bad spec files at the command line (CONTRACT §1 rules, §3 "bad input").

Every file in ``tests/malformed/`` is the same small, valid spec (QFT Toolbox
example 2 shape, k·a/(s(s+a))) with ONE thing broken. ``CASES`` says, for each
file, which text is the broken part, what the valid text was, and which
table/key the error message must name. The contract for bad input: exit
status 2, one clear message naming the file, table and key, no traceback,
nothing written, the input file untouched.

Most files are run in-process through ``qftsynth.cli.main`` (fast); a few
through a real ``python -m qftsynth`` subprocess.
"""

from __future__ import annotations

import subprocess
import sys
import warnings
from dataclasses import dataclass
from pathlib import Path

import pytest

import qftsynth
from qftsynth.cli import main

MALFORMED = Path(__file__).parent / "malformed"


@dataclass(frozen=True)
class Case:
    stem: str          # tests/malformed/<stem>.toml
    why: str           # what is wrong (also the file's header comment)
    valid: str         # the valid text ...
    broken: str        # ... and what the file has instead (exactly once)
    names: tuple[str, ...]  # the error message must contain each of these

    @property
    def path(self) -> Path:
        return MALFORMED / f"{self.stem}.toml"


_PLANT_BLOCK = (
    '[plant]\nnum = ["ka"]\nden = ["1", "a", "0"]\ndelay = 0.0\n\n[plant.let]\nka = "k*a"\n\n'
    "[plant.parameters]\nk = { nominal = 1.0, min = 1.0, max = 3.0 }\n"
    "a = { nominal = 1.0, min = 1.0, max = 10.0 }\n\n[templates]"
)
_SPECS_BLOCK = (
    '[[specs]]\ntype = "stability"\nbound = 1.2\n\n[[specs]]\ntype = "tracking"\n'
    "upper = { num = [0.6584, 19.752], den = [1, 4, 19.752] }\n"
    "lower = { gain = 120, zeros = [], poles = [-3, -4, -10] }\nband = [0.0, 10.0]\n\n"
    "[controller]"
)
_UPPER = "upper = { num = [0.6584, 19.752], den = [1, 4, 19.752] }\n"
_LOWER = "lower = { gain = 120, zeros = [], poles = [-3, -4, -10] }\n"
_PAIR = '"-2.8+2.8566j", "-2.8-2.8566j"'
# the base plant as num/den, and pieces of the same plant in state space (CONTRACT §7)
_TF = 'num = ["ka"]\nden = ["1", "a", "0"]\n'
_A = 'A = [[0, 1], [0, "-a"]]\n'
_B = 'B = [[0], ["ka"]]\n'
_C = 'C = [[1, 0]]\n'
_CTRL = "[controller]\nreal_zeros = 2"
_GD = 'D = { num = ["ka"], den = [1, "a", 0] }\n'
_GENERAL = ('[[specs]]\ntype = "general"\nA = 0\nB = { num = ["ka"], den = [1, "a", 0] }\n'
            "C = 1\n" + _GD + "bound = 1.2\n\n")

# the plant, templates, frequencies and verification of the base spec, and the same in
# the data form of [plant] (CONTRACT §7) with tests/malformed/rig_ok.csv: two cases at
# 0.01 ... 100 rad/s of k a/(s (s + a)); a data case breaks one key of it or names a
# small CSV of its own, tests/malformed/rig_<what>.csv
_MODEL_BLOCK = (
    '[plant]\nnum = ["ka"]\nden = ["1", "a", "0"]\ndelay = 0.0\n\n[plant.let]\nka = "k*a"\n\n'
    "[plant.parameters]\nk = { nominal = 1.0, min = 1.0, max = 3.0 }\n"
    "a = { nominal = 1.0, min = 1.0, max = 10.0 }\n\n[templates]\nmethod = \"grid\"\n"
    "points = 3\nseed = 0\n\n[frequencies]\ndesign = [0.1, 1, 10]\n"
    "check = { min = 0.01, max = 100.0, points = 200 }\n\n[verification]\nrandom = 50\n"
)


def _data(csv: str = "rig_ok.csv", plant: str = "unstable_poles = 0\nintegrators = 1\n",
          frequencies: str = "design = [0.1, 1, 10]\ncheck = { min = 0.01, max = 100.0 }\n",
          more: str = "") -> str:
    return (f'[plant]\ndata = "{csv}"\n{plant}\n[frequencies]\n{frequencies}' + more)


CASES = [
    # -- missing required keys ----------------------------------------------
    Case("missing_name", "no top-level 'name'",
         'name = "malformed-base"\ndescription', "description",
         ("key 'name'", "missing required key")),
    Case("missing_plant", "no [plant] table at all",
         _PLANT_BLOCK, "[templates]", ("key 'plant'", "missing required key")),
    Case("missing_plant_num", "[plant] without 'num'",
         '[plant]\nnum = ["ka"]\n', "[plant]\n", ("[plant]", "key 'num'", "missing")),
    Case("missing_plant_den", "[plant] without 'den'",
         'den = ["1", "a", "0"]\ndelay', "delay", ("[plant]", "key 'den'", "missing")),
    Case("missing_design", "[frequencies] without 'design'",
         "design = [0.1, 1, 10]\ncheck", "check", ("[frequencies]", "key 'design'", "missing")),
    Case("missing_specs", "no [[specs]] at all",
         _SPECS_BLOCK, "[controller]", ("key 'specs'", "missing required key")),
    Case("missing_bound", "stability spec without 'bound'",
         'type = "stability"\nbound = 1.2\n', 'type = "stability"\n',
         ("[[specs]] #1 (stability)", "key 'bound'", "missing")),
    Case("missing_upper", "tracking spec without 'upper'",
         'type = "tracking"\n' + _UPPER, 'type = "tracking"\n',
         ("[[specs]] #2 (tracking)", "key 'upper'", "missing")),
    Case("missing_lower", "tracking spec without 'lower'",
         _LOWER + "band", "band", ("[[specs]] #2 (tracking)", "key 'lower'", "missing")),
    Case("missing_type", "a spec without 'type'",
         'type = "stability"\nbound = 1.2', "bound = 1.2",
         ("[[specs]] #1", "key 'type'", "missing")),
    Case("missing_param_max", "uncertain parameter without 'max'",
         "k = { nominal = 1.0, min = 1.0, max = 3.0 }", "k = { nominal = 1.0, min = 1.0 }",
         ("[plant.parameters.k]", "key 'max'", "missing")),
    Case("missing_hand_controller", "hand design without 'controller'",
         'name = "lead"\ncontroller = { gain = 50.0, zeros = [-1.0], poles = [-20.0] }\n',
         'name = "lead"\n', ("[[hand_designs]] #2", "key 'controller'", "missing")),
    # -- unknown keys, with the nearest valid key suggested -------------------
    Case("unknown_top_key", "misspelt top-level table",
         "[frequencies]", "[frequncies]", ("key 'frequncies'", "did you mean 'frequencies'")),
    Case("unknown_plant_key", "misspelt key in [plant]",
         "delay = 0.0", "dealy = 0.0", ("[plant]", "key 'dealy'", "did you mean 'delay'")),
    Case("unknown_parameter_key", "misspelt key in a parameter table",
         "k = { nominal = 1.0,", "k = { nominl = 1.0,",
         ("[plant.parameters.k]", "key 'nominl'", "did you mean 'nominal'")),
    Case("unknown_templates_key", "misspelt key in [templates]",
         "points = 3\n", "pionts = 3\n",
         ("[templates]", "key 'pionts'", "did you mean 'points'")),
    Case("unknown_frequencies_key", "misspelt key in [frequencies]",
         "design = [0.1", "degign = [0.1",
         ("[frequencies]", "key 'degign'", "did you mean 'design'")),
    Case("unknown_check_key", "misspelt key in frequencies.check",
         "points = 200 }", "npoints = 200 }",
         ("[frequencies.check]", "key 'npoints'", "did you mean 'points'")),
    Case("unknown_verification_key", "misspelt key in [verification]",
         "random = 50", "randon = 50",
         ("[verification]", "key 'randon'", "did you mean 'random'")),
    Case("unknown_spec_key", "misspelt key in a spec",
         "band = [0.0, 10.0]", "bnad = [0.0, 10.0]",
         ("[[specs]] #2 (tracking)", "key 'bnad'", "did you mean 'band'")),
    Case("unknown_controller_key", "misspelt key in [controller]",
         "real_zeros = 2", "real_zeroes = 2",
         ("[controller]", "key 'real_zeroes'", "did you mean 'real_zeros'")),
    Case("unknown_prefilter_key", "misspelt key in [prefilter]",
         "[prefilter]\ncomplex_poles = 1", "[prefilter]\ncomplex_pole = 1",
         ("[prefilter]", "key 'complex_pole'", "did you mean 'complex_poles'")),
    Case("unknown_hand_key", "misspelt key in a hand design",
         "controller = { gain = 50.0", "controler = { gain = 50.0",
         ("[[hand_designs]] #2", "key 'controler'", "did you mean 'controller'")),
    Case("unknown_tf_key", "misspelt key in a {num, den} transfer function",
         "den = [1, 4, 19.752]", "dne = [1, 4, 19.752]",
         ("[[specs]] #2 (tracking)", "key 'upper'", "'dne'", "did you mean 'den'")),
    Case("unknown_zpk_key", "misspelt key in a {gain, zeros, poles} transfer function",
         "poles = [" + _PAIR, "polse = [" + _PAIR,
         ("[[hand_designs]] #1", "key 'prefilter'", "'polse'", "did you mean 'poles'")),
    # -- invalid numbers ------------------------------------------------------
    Case("min_gt_max", "parameter with min > max",
         "a = { nominal = 1.0, min = 1.0, max = 10.0 }", "a = { min = 12.0, max = 10.0 }",
         ("[plant.parameters.a]", "key 'min'", "min 12 > max 10")),
    Case("nominal_outside", "nominal outside [min, max]",
         "a = { nominal = 1.0,", "a = { nominal = 0.5,",
         ("[plant.parameters.a]", "key 'nominal'", "outside")),
    Case("inf_bound", "TOML inf as a spec bound",
         "bound = 1.2", "bound = inf", ("[[specs]] #1 (stability)", "key 'bound'", "finite")),
    Case("nan_parameter", "TOML nan as a parameter limit",
         "max = 10.0 }", "max = nan }", ("[plant.parameters.a]", "key 'max'", "finite")),
    Case("empty_design", "empty design frequency list",
         "design = [0.1, 1, 10]", "design = []", ("[frequencies]", "key 'design'")),
    Case("zero_design_frequency", "design frequency 0",
         "design = [0.1, 1, 10]", "design = [0.1, 0, 10]",
         ("[frequencies]", "key 'design'", "> 0")),
    Case("negative_design_frequency", "negative design frequency",
         "design = [0.1, 1, 10]", "design = [0.1, -1, 10]",
         ("[frequencies]", "key 'design'", "> 0")),
    Case("design_frequency_unit", "design frequency 1e15 rad/s (a unit mistake)",
         "design = [0.1, 1, 10]", "design = [0.1, 1, 1e15]",
         ("[frequencies]", "key 'design'", "rad/s")),
    Case("check_min_ge_max", "check grid with min >= max",
         "check = { min = 0.01, max = 100.0", "check = { min = 100.0, max = 100.0",
         ("[frequencies.check]", "key 'min'", ">=")),
    Case("huge_integer", "an integer beyond TOML's 64-bit range",
         "seed = 0", "seed = 100000000000000000000000",
         ("[templates]", "key 'seed'", "64-bit")),
    Case("too_many_samples", "a grid of 900 x 900 plants",
         "points = 3\n", "points = 900\n", ("[templates]", "key 'points'", "fewer points")),
    # -- the plant ------------------------------------------------------------
    Case("improper_plant", "numerator degree 3 > denominator degree 2",
         'num = ["ka"]', 'num = ["1", "0", "0", "ka"]',
         ("[plant]", "key 'num'", "improper")),
    Case("improper_at_sample", "proper at the nominal k = 1, improper for k > 1",
         'num = ["ka"]', 'num = ["k - 1", "0", "0", "ka"]',
         ("[plant]", "key 'num'", "improper", "k=2")),
    # linspace(1, 3, 3) = [1, 2, 3] hits k = 2 exactly
    Case("division_by_zero", "den[2] = 1/(k - 2) is infinite at the grid point k = 2",
         'den = ["1", "a", "0"]', 'den = ["1", "a", "1/(k - 2)"]',
         ("[plant]", "key 'den'", "not finite", "k=2")),
    Case("nonfinite_let", "let ka = k*a*log(k - 1) is -inf at k = 1",
         'ka = "k*a"', 'ka = "k*a*log(k - 1)"', ("[plant.let]", "key 'ka'", "not finite")),
    Case("overflow_let", "10**10**10 overflows to inf",
         'ka = "k*a"', 'ka = "k*a*10**10**10"', ("[plant.let]", "key 'ka'", "not finite")),
    Case("negative_delay", "negative time delay",
         "delay = 0.0", "delay = -0.1", ("[plant]", "key 'delay'", ">= 0")),
    # -- bands ----------------------------------------------------------------
    Case("band_lo_ge_hi", "band with lo >= hi",
         "band = [0.0, 10.0]", "band = [10.0, 10.0]",
         ("[[specs]] #2 (tracking)", "key 'band'", "lo < hi")),
    Case("band_negative_lo", "band with lo < 0",
         "band = [0.0, 10.0]", "band = [-1.0, 10.0]",
         ("[[specs]] #2 (tracking)", "key 'band'", "< 0")),
    # -- wrong types ----------------------------------------------------------
    Case("string_for_number", "points given as a string",
         "points = 3\n", 'points = "3"\n', ("[templates]", "key 'points'", "expected a number")),
    Case("bool_for_number", "a boolean as a spec bound",
         "bound = 1.2", "bound = true", ("[[specs]] #1 (stability)", "key 'bound'", "boolean")),
    Case("list_for_parameter_table", "a list where a parameter table belongs",
         "k = { nominal = 1.0, min = 1.0, max = 3.0 }", "k = [1.0, 3.0]",
         ("[plant.parameters]", "key 'k'", "got a list")),
    Case("list_for_tf_table", "a list where a transfer function belongs",
         "controller = { gain = 50.0, zeros = [-1.0], poles = [-20.0] }",
         "controller = [50.0, -1.0, -20.0]",
         ("[[hand_designs]] #2", "key 'controller'", "got a list")),
    Case("empty_name", "empty problem name",
         'name = "malformed-base"', 'name = ""', ("key 'name'", "empty")),
    # -- expressions: data, never code ----------------------------------------
    Case("unsafe_import", "__import__ in an expression",
         'ka = "k*a"', "ka = \"__import__('os').system('touch pwned')\"",
         ("[plant.let]", "key 'ka'", "not allowed")),
    Case("unsafe_dunder_import", "a call of __import__",
         'num = ["ka"]', "num = [\"__import__('os')\"]",
         ("[plant]", "key 'num'", "'__import__' is not allowed")),
    Case("unsafe_attribute", "attribute access in an expression",
         'ka = "k*a"', 'ka = "k.__class__"', ("[plant.let]", "key 'ka'", "attribute access")),
    Case("unsafe_lambda", "a lambda in an expression",
         'ka = "k*a"', 'ka = "(lambda: k)()"', ("[plant.let]", "key 'ka'", "lambda")),
    Case("unsafe_subscript", "a subscript in an expression",
         'num = ["ka"]', 'num = ["ka[0]"]', ("[plant]", "key 'num'", "subscripts")),
    Case("unsafe_comparison", "a comparison in an expression",
         'den = ["1", "a", "0"]', 'den = ["1", "a > 1", "0"]',
         ("[plant]", "key 'den'", "comparisons")),
    Case("unknown_function", "a function outside sqrt exp log sin cos tan abs",
         'ka = "k*a"', 'ka = "eval(1)"', ("[plant.let]", "key 'ka'", "'eval'")),
    Case("unknown_name", "a name that is no parameter or let name",
         'num = ["ka"]', 'num = ["kb"]', ("[plant]", "key 'num'", "unknown name 'kb'")),
    # -- TOML syntax ----------------------------------------------------------
    Case("toml_unclosed_array", "an array without its closing bracket",
         'den = ["1", "a", "0"]\n', 'den = ["1", "a", "0"\n', ("malformed TOML", "line 8")),
    Case("toml_duplicate_key", "the same key twice in one table",
         "points = 3\n", "points = 3\npoints = 4\n", ("malformed TOML", "line 20")),
    # -- transfer functions and hand designs ----------------------------------
    Case("zpk_not_conjugate", "a complex pole without its conjugate",
         _PAIR, '"-2.8+2.8566j", "-2.8-2.8j"',
         ("[[hand_designs]] #1", "key 'prefilter'", "conjugate")),
    Case("zpk_bad_complex", "complex roots written with i instead of j",
         _PAIR, '"-2.8+2.8566i", "-2.8-2.8566i"',
         ("[[hand_designs]] #1", "key 'prefilter'", "complex")),
    Case("duplicate_hand_names", "two hand designs named 'manual'",
         'name = "lead"\ncontroller = { gain', 'name = "manual"\ncontroller = { gain',
         ("[[hand_designs]] #2", "key 'name'", "duplicate")),
    Case("stability_bound_below_one", "stability bound 0.5 < 1 cannot be met",
         "bound = 1.2", "bound = 0.5", ("[[specs]] #1 (stability)", "key 'bound'", "< 1")),
    # -- structures -----------------------------------------------------------
    Case("negative_count", "negative real_zeros",
         "real_zeros = 2", "real_zeros = -1", ("[controller]", "key 'real_zeros'", ">= 0")),
    Case("noninteger_count", "a non-integer count of real poles",
         "real_poles = 1\n", "real_poles = 1.5\n",
         ("[controller]", "key 'real_poles'", "integer")),
    Case("sign_two", "controller sign 2 (only auto, 1 or -1 are valid)",
         'sign = "auto"', "sign = 2", ("[controller]", "key 'sign'", '"auto", 1 or -1')),
    Case("improper_controller", "controller structure with more zeros than poles",
         "real_zeros = 2", "real_zeros = 5", ("[controller]", "improper")),
    Case("root_range_reversed", "controller root_range with lo > hi",
         'sign = "auto"', 'sign = "auto"\nroot_range = [100.0, 0.1]',
         ("[controller]", "key 'root_range'", "lo < hi")),
    Case("root_range_single", "controller root_range with one entry",
         'sign = "auto"', 'sign = "auto"\nroot_range = [100.0]',
         ("[controller]", "key 'root_range'", "[lo, hi]", "1 entry")),
    # -- fixed controller elements ([controller] fixed) ------------------------
    Case("fixed_improper", "a fixed controller part with more zeros than poles",
         'sign = "auto"', 'sign = "auto"\nfixed = { num = [1, 0, 400], den = [1, 40] }',
         ("[controller]", "key 'fixed'", "improper (2 zeros > 1 pole)")),
    Case("fixed_bad_entry", "a misspelt key in the second fixed controller element",
         'sign = "auto"', 'sign = "auto"\nfixed = [{ num = [1, 2, 400], den = [1, 28, 400] '
         '}, { num = [1], dne = [0.01, 1] }]',
         ("[controller]", "key 'fixed'", "fixed #2 of 2", "did you mean 'den'")),
    Case("fixed_with_sampling", "fixed controller elements in a sampled-data problem",
         'sign = "auto"', 'sign = "auto"\nfixed = { num = [1, 2, 400], den = [1, 28, 400] }'
         '\n\n[sampling]\nperiod = 0.001',
         ("[controller]", "key 'fixed'", "not supported for sampled-data problems")),
    # -- sampled-data problems (CONTRACT §5) ----------------------------------
    Case("root_range_digital", "controller root_range in a sampled-data problem",
         'sign = "auto"\n', 'sign = "auto"\nroot_range = [0.1, 100.0]\n\n[sampling]\n'
         "period = 0.001\n", ("[controller]", "key 'root_range'", "z-plane")),
    Case("sampling_above_nyquist", "design frequency above the Nyquist frequency pi/T",
         "[controller]\nreal_zeros = 2", "[sampling]\nperiod = 0.5\n\n[controller]\nreal_zeros = 2",
         ("[frequencies]", "key 'design'", "Nyquist")),
    Case("sampling_period_negative", "negative sampling period",
         "[controller]\nreal_zeros = 2",
         "[sampling]\nperiod = -0.001\n\n[controller]\nreal_zeros = 2",
         ("[sampling]", "key 'period'", "> 0")),
    Case("sampling_unknown_key", "misspelt key in [sampling]",
         "[controller]\nreal_zeros = 2",
         "[sampling]\nperiod = 0.001\ncomputation_dealy = 1\n\n[controller]\nreal_zeros = 2",
         ("[sampling]", "computation_dealy", "did you mean 'computation_delay'")),
    Case("discretize_without_sampling", "discretize in a hand design of a continuous problem",
         'name = "lead"\n', 'name = "lead"\ndiscretize = "tustin"\n',
         ("[[hand_designs]] #2", "key 'discretize'", "[sampling]")),
    Case("discretize_unknown_method", "misspelt discretization method",
         '[[hand_designs]]\nname = "lead"\n',
         '[sampling]\nperiod = 0.001\n\n[[hand_designs]]\nname = "lead"\ndiscretize = "tustn"\n',
         ("[[hand_designs]] #2", "key 'discretize'", "did you mean 'tustin'")),
    Case("unknown_method", "misspelt sampling method",
         'method = "grid"', 'method = "grdi"',
         ("[templates]", "key 'method'", "did you mean 'grid'")),
    # -- step-response targets (CONTRACT §6) ----------------------------------
    Case("step_with_upper", "step targets and an upper bound in one tracking spec",
         'type = "tracking"\n' + _UPPER,
         'type = "tracking"\nstep = { overshoot = 0.2, settling_time = 2.0 }\n' + _UPPER,
         ("[[specs]] #2 (tracking)", "key 'upper'", "not both")),
    Case("step_overshoot_percent", "step overshoot given in per cent",
         'type = "tracking"\n' + _UPPER + _LOWER,
         'type = "tracking"\nstep = { overshoot = 20, settling_time = 2.0 }\n',
         ("[[specs]] #2 (tracking).step", "key 'overshoot'", "0.2")),
    Case("step_unknown_key", "misspelt key in step targets",
         'type = "tracking"\n' + _UPPER + _LOWER,
         'type = "tracking"\nstep = { overshoot = 0.2, setling_time = 2.0 }\n',
         ("[[specs]] #2 (tracking).step", "setling_time", "did you mean 'settling_time'")),
    Case("step_missing_settling", "step targets without a settling time",
         'type = "tracking"\n' + _UPPER + _LOWER,
         'type = "tracking"\nstep = { overshoot = 0.2 }\n',
         ("[[specs]] #2 (tracking).step", "key 'settling_time'", "missing")),
    Case("step_rise_after_settling", "step rise time longer than the settling time",
         'type = "tracking"\n' + _UPPER + _LOWER,
         'type = "tracking"\nstep = { overshoot = 0.2, settling_time = 2.0, rise_time = 3.0 }\n',
         ("[[specs]] #2 (tracking).step", "key 'rise_time'", "shorter")),
    Case("step_band_percent", "settling band given in per cent",
         'type = "tracking"\n' + _UPPER + _LOWER,
         'type = "tracking"\nstep = { overshoot = 0.2, settling_time = 2.0, settling_band = 2 }\n',
         ("[[specs]] #2 (tracking).step", "key 'settling_band'", "0.02")),
    # -- margins and general specs (CONTRACT §6) ------------------------------
    Case("margins_no_keys", "margins spec with neither gain_margin_db nor phase_margin_deg",
         _CTRL, '[[specs]]\ntype = "margins"\n\n' + _CTRL,
         ("[[specs]] #3 (margins)", "key 'gain_margin_db'", "phase_margin_deg or both")),
    Case("margins_negative_gain", "negative gain margin",
         _CTRL, '[[specs]]\ntype = "margins"\ngain_margin_db = -6.0\n\n' + _CTRL,
         ("[[specs]] #3 (margins)", "key 'gain_margin_db'", "> 0 dB")),
    Case("margins_gain_nan", "gain margin not finite",
         _CTRL, '[[specs]]\ntype = "margins"\ngain_margin_db = nan\n\n' + _CTRL,
         ("[[specs]] #3 (margins)", "key 'gain_margin_db'", "finite")),
    Case("margins_phase_180", "phase margin of 180 degrees",
         _CTRL, '[[specs]]\ntype = "margins"\nphase_margin_deg = 180\n\n' + _CTRL,
         ("[[specs]] #3 (margins)", "key 'phase_margin_deg'", "(0, 180)")),
    Case("margins_phase_zero", "phase margin of 0 degrees",
         _CTRL, '[[specs]]\ntype = "margins"\nphase_margin_deg = 0\n\n' + _CTRL,
         ("[[specs]] #3 (margins)", "key 'phase_margin_deg'", "(0, 180)")),
    Case("margins_phase_string", "phase margin given as a string",
         _CTRL, '[[specs]]\ntype = "margins"\nphase_margin_deg = "40"\n\n' + _CTRL,
         ("[[specs]] #3 (margins)", "key 'phase_margin_deg'", "expected a number")),
    Case("general_missing_d", "general spec without D",
         _CTRL, _GENERAL.replace(_GD, "") + _CTRL,
         ("[[specs]] #3 (general)", "key 'D'", "missing")),
    Case("general_missing_bound", "general spec without bound",
         _CTRL, _GENERAL.replace("bound = 1.2\n", "") + _CTRL,
         ("[[specs]] #3 (general)", "key 'bound'", "missing")),
    Case("general_unknown_name", "general spec term naming an unknown parameter",
         _CTRL, _GENERAL.replace("A = 0", 'A = "q*k"') + _CTRL,
         ("[[specs]] #3 (general)", "key 'A'", "unknown name 'q'")),
    Case("general_cd_zero", "general spec with C = 0 and D = 0",
         _CTRL, _GENERAL.replace("C = 1", "C = 0").replace(_GD, "D = 0\n") + _CTRL,
         ("[[specs]] #3 (general)", "key 'D'", "identically zero")),
    Case("general_unknown_key", "misspelt key in a general spec",
         _CTRL, _GENERAL.replace("C = 1", "E = 1") + _CTRL,
         ("[[specs]] #3 (general)", "key 'E'", "valid keys: A, B, C, D")),
    Case("general_term_zero_den", "general spec term with a zero denominator for a sample",
         _CTRL, _GENERAL.replace("A = 0", 'A = { num = [1], den = ["k - 2"] }') + _CTRL,
         ("[[specs]] #3 (general)", "key 'A'", "not finite")),
    Case("unknown_spec_type", "misspelt spec type",
         'type = "stability"', 'type = "stabilty"',
         ("[[specs]] #1", "key 'type'", "did you mean 'stability'")),
    # -- state-space plants (CONTRACT §7) --------------------------------------
    Case("ss_both_forms", "num/den and A/B/C in one [plant]", _TF, _TF + _A + _B + _C,
         ("[plant]", "key 'A'", "both in transfer-function form")),
    Case("ss_missing_c", "a state-space [plant] without C", _TF, _A + _B,
         ("[plant]", "key 'C'", "missing required key")),
    Case("ss_a_not_square", "a 2x3 state matrix A", _TF,
         'A = [[0, 1, 0], [0, "-a", 0]]\n' + _B + _C, ("[plant]", "key 'A'", "square", "2×3")),
    Case("ss_a_empty", "an empty state matrix A", _TF, "A = []\n" + _B + _C,
         ("[plant]", "key 'A'", "empty")),
    Case("ss_rows_ragged", "rows of A of different lengths", _TF,
         "A = [[0, 1], [0]]\n" + _B + _C,
         ("[plant]", "key 'A'", "row 1 has 1 entries", "same length")),
    Case("ss_b_not_column", "B written as a row", _TF, _A + 'B = [[0, "ka"]]\n' + _C,
         ("[plant]", "key 'B'", "2×1", "1×2")),
    Case("ss_c_not_row", "C written as a column", _TF, _A + _B + "C = [[1], [0]]\n",
         ("[plant]", "key 'C'", "1×2", "2×1")),
    Case("ss_d_not_scalar", "D with two entries", _TF, _A + _B + _C + "D = [[0, 0]]\n",
         ("[plant]", "key 'D'", "1×1", "1×2")),
    Case("ss_entry_not_number", "a boolean entry in A", _TF,
         "A = [[0, 1], [0, true]]\n" + _B + _C,
         ("[plant]", "key 'A'", "A[1][1]", "number or an expression")),
    Case("ss_unknown_name", "an unknown name in an entry of B", _TF,
         _A + 'B = [[0], ["kb"]]\n' + _C, ("[plant]", "key 'B'", "B[1][0]", "unknown name 'kb'")),
    Case("ss_not_finite", "A[1][1] = -a/(k - 2) is infinite at the grid point k = 2", _TF,
         'A = [[0, 1], [0, "-a/(k - 2)"]]\n' + _B + _C,
         ("[plant]", "key 'A'", "not finite", "k=2")),
    Case("ss_no_input", "B identically zero", _TF, _A + "B = [[0], [0]]\n" + _C,
         ("[plant]", "key 'B'", "no input")),
    Case("ss_with_sampling", "a state-space plant in a sampled-data problem",
         _TF + "delay = 0.0\n", _A + _B + _C + "delay = 0.0\n\n[sampling]\nperiod = 0.001\n",
         ("[plant]", "key 'A'", "cannot be sampled", "[sampling]")),
    # -- measured plants: [plant] data = "file.csv" (CONTRACT §7) ------------
    Case("data_file_missing", "data plant whose CSV file does not exist",
         _MODEL_BLOCK, _data("rig_nowhere.csv"),
         ("[plant]", "key 'data'", "cannot read data file", "rig_nowhere.csv")),
    Case("data_missing_column", "data CSV without the 'im' column",
         _MODEL_BLOCK, _data("rig_missing_column.csv"),
         ("[plant]", "key 'data'", "rig_missing_column.csv, line 2", "missing column 'im'")),
    Case("data_no_header", "data CSV without a header row",
         _MODEL_BLOCK, _data("rig_no_header.csv"),
         ("[plant]", "key 'data'", "rig_no_header.csv, line 1", "unknown column")),
    Case("data_not_a_number", "data CSV with a value that is not a number",
         _MODEL_BLOCK, _data("rig_not_a_number.csv"),
         ("[plant]", "key 'data'", "line 5, column 're'", "not a number: 'x0.5'")),
    Case("data_not_finite", "data CSV with a nan",
         _MODEL_BLOCK, _data("rig_not_finite.csv"),
         ("[plant]", "key 'data'", "line 5, column 'im'", "must be finite")),
    Case("data_omega_not_positive", "data CSV with omega = 0",
         _MODEL_BLOCK, _data("rig_omega_zero.csv"),
         ("[plant]", "key 'data'", "line 3, column 'omega'", "must be > 0")),
    Case("data_duplicate_frequency", "data CSV repeating a frequency of a case",
         _MODEL_BLOCK, _data("rig_duplicate_frequency.csv"),
         ("[plant]", "key 'data'", "line 5, column 'omega'", "repeats line 4")),
    Case("data_case_frequencies", "data CSV whose cases have different frequencies",
         _MODEL_BLOCK, _data("rig_case_frequencies.csv"),
         ("[plant]", "key 'data'", "line 10, column 'omega'", "case 'B'",
          "every case must have the same frequencies")),
    Case("data_one_frequency", "data CSV with a single frequency",
         _MODEL_BLOCK, _data("rig_one_frequency.csv"),
         ("[plant]", "key 'data'", "at least 2")),
    Case("data_missing_unstable_poles", "data plant without unstable_poles",
         _MODEL_BLOCK, _data(plant="integrators = 1\n"),
         ("[plant]", "key 'unstable_poles'", "missing required key")),
    Case("data_unstable_poles_negative", "data plant with unstable_poles = -1",
         _MODEL_BLOCK, _data(plant="unstable_poles = -1\nintegrators = 1\n"),
         ("[plant]", "key 'unstable_poles'", "whole number >= 0")),
    Case("data_unknown_key", "misspelt key of a data plant",
         _MODEL_BLOCK, _data(plant="unstable_poles = 0\nintegrator = 1\n"),
         ("[plant]", "key 'integrator'", "did you mean 'integrators'")),
    Case("data_with_num", "data plant that also gives num",
         _MODEL_BLOCK, _data(plant='unstable_poles = 0\nnum = ["1"]\n'),
         ("[plant]", "key 'num'", "a data plant takes no 'num'")),
    Case("data_nominal_case_unknown", "nominal_case that is not a case of the data",
         _MODEL_BLOCK, _data(plant='unstable_poles = 0\nintegrators = 1\nnominal_case = "C"\n'),
         ("[plant]", "key 'nominal_case'", "no case 'C'")),
    Case("data_with_templates", "data plant with a [templates] table",
         _MODEL_BLOCK, _data(more='\n[templates]\nmethod = "grid"\n'),
         ("[templates]", "measured cases")),
    Case("data_verification_points", "data plant with [verification] random",
         _MODEL_BLOCK, _data(more="\n[verification]\nrandom = 50\n"),
         ("[verification]", "key 'random'", "only tolerance_db")),
    Case("data_check_points", "data plant with check points",
         _MODEL_BLOCK, _data(frequencies="design = [0.1, 1, 10]\n"
                             "check = { min = 0.01, max = 100.0, points = 200 }\n"),
         ("[frequencies.check]", "key 'points'", "measured frequencies")),
    Case("data_design_outside", "design frequency above the measured range",
         _MODEL_BLOCK, _data(frequencies="design = [0.1, 1, 1000]\n"),
         ("[frequencies]", "key 'design'", "outside the measured data's range")),
]

IDS = [c.stem for c in CASES]


def test_corpus_matches_table():
    """Every file in tests/malformed/ has a row in CASES and vice versa."""
    files = sorted(p.stem for p in MALFORMED.glob("*.toml"))
    assert files == sorted(IDS)
    assert len(set(IDS)) == len(IDS) >= 25


@pytest.mark.parametrize("case", CASES, ids=IDS)
def test_exactly_one_thing_is_wrong(case: Case):
    """Undoing the one broken spot gives a spec that loads: the file is otherwise valid."""
    text = case.path.read_text(encoding="utf-8")
    assert text.count(case.broken) == 1
    repaired = text.replace(case.broken, case.valid)
    problem = qftsynth.loads_spec(repaired, file="repaired")
    assert problem.hand_design("manual").name == "manual"


@pytest.mark.parametrize("case", CASES, ids=IDS)
def test_loader_error_names_key(case: Case):
    with pytest.raises(qftsynth.SpecError) as info:
        qftsynth.load_spec(case.path)
    err = info.value
    assert err.file == str(case.path)
    text = str(err)
    for name in case.names:
        assert name in text, f"{name!r} missing from {text!r}"


def _snapshot(path: Path) -> tuple[bytes, int]:
    st = path.stat()
    return path.read_bytes(), st.st_mtime_ns


def _assert_one_clear_message(stderr: str, path: Path, case: Case) -> None:
    assert "Traceback" not in stderr
    lines = stderr.strip().splitlines()
    assert len(lines) == 1, stderr
    line = lines[0]
    assert line.startswith("qftsynth: error: "), line
    assert str(path) in line
    for name in case.names:
        assert name in line, f"{name!r} missing from {line!r}"


@pytest.mark.parametrize("command", ["check", "bounds"])
@pytest.mark.parametrize("case", CASES, ids=IDS)
def test_cli_in_process(case: Case, command: str, tmp_path: Path, monkeypatch, capsys):
    monkeypatch.chdir(tmp_path)  # the default --out and any stray file would land here
    before = _snapshot(case.path)
    out = tmp_path / "out"
    argv = [command, str(case.path), "--out", str(out)]
    if command == "check":
        argv += ["--hand", "manual"]
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        status = main(argv)
    captured = capsys.readouterr()
    assert status == 2
    assert captured.out == ""
    _assert_one_clear_message(captured.err, case.path, case)
    assert [str(w.message) for w in caught] == []
    assert not out.exists()
    assert list(tmp_path.iterdir()) == []  # nothing written anywhere (no ./qftsynth-out, no pwned)
    assert _snapshot(case.path) == before


_SUBPROCESS = ["toml_unclosed_array", "unsafe_import", "division_by_zero", "unknown_parameter_key",
               "missing_name", "huge_integer"]


@pytest.mark.parametrize("stem", _SUBPROCESS)
def test_cli_subprocess(stem: str, tmp_path: Path):
    case = next(c for c in CASES if c.stem == stem)
    before = _snapshot(case.path)
    out = tmp_path / "out"
    command = ["bounds", str(case.path), "--out", str(out)]
    if stem in ("unsafe_import", "toml_unclosed_array", "missing_name"):
        command = ["check", str(case.path), "--hand", "manual", "--out", str(out)]
    proc = subprocess.run([sys.executable, "-m", "qftsynth", *command], cwd=tmp_path,
                          capture_output=True, text=True, timeout=60)
    assert proc.returncode == 2, proc.stderr
    assert proc.stdout == ""
    _assert_one_clear_message(proc.stderr, case.path, case)
    assert not out.exists()
    assert list(tmp_path.iterdir()) == []
    assert _snapshot(case.path) == before


def test_cli_unreadable_inputs(tmp_path: Path, monkeypatch, capsys):
    monkeypatch.chdir(tmp_path)
    missing = tmp_path / "nope.toml"
    latin1 = tmp_path / "latin1.toml"
    latin1.write_bytes('name = "caf\xe9"\n'.encode("latin-1"))
    folder = tmp_path / "folder.toml"
    folder.mkdir()
    for path, fragment in ((missing, "cannot read"), (latin1, "not UTF-8"),
                           (folder, "cannot read")):
        assert main(["bounds", str(path), "--out", str(tmp_path / "out")]) == 2
        err = capsys.readouterr().err
        assert err.count("\n") == 1 and str(path) in err and fragment in err, err
    assert sorted(p.name for p in tmp_path.iterdir()) == ["folder.toml", "latin1.toml"]


def test_cli_unknown_hand_design(tmp_path: Path, monkeypatch, capsys):
    """A valid spec but a hand design it does not have: bad input, names the known ones."""
    monkeypatch.chdir(tmp_path)
    spec = tmp_path / "base.toml"
    spec.write_text(CASES[0].path.read_text().replace(CASES[0].broken, CASES[0].valid))
    assert main(["check", str(spec), "--hand", "manul", "--out", str(tmp_path / "out")]) == 2
    err = capsys.readouterr().err
    assert "'manul'" in err and "manual, lead" in err and str(spec) in err
    assert not (tmp_path / "out").exists()


# -- synth --start FILE: a design.json of the spec's kind, or bad input naming it --------

_DESIGN = {"format": "qftsynth.design/1", "problem": "malformed-base",
           "controller": {"gain": 50.0, "zeros": [[-1.0, 0.0]], "poles": [[-20.0, 0.0]]},
           "prefilter": None}


def _base_spec(tmp_path: Path, sampled: bool = False) -> Path:
    text = CASES[0].path.read_text().replace(CASES[0].broken, CASES[0].valid)
    if sampled:
        text = text.replace("[controller]", "[sampling]\nperiod = 0.001\n\n[controller]", 1)
        text = text.split("[[hand_designs]]")[0]  # the continuous hand designs do not fit
    spec = tmp_path / ("sampled.toml" if sampled else "base.toml")
    spec.write_text(text)
    qftsynth.load_spec(spec)  # valid
    return spec


@pytest.mark.parametrize(("what", "content", "sampled", "fragments"), [
    ("missing", None, False, ("cannot read design file",)),
    ("not_json", "{ not json", False, ("invalid JSON",)),
    ("wrong_format", {**_DESIGN, "format": "other/1"}, False, ("key 'format'",
                                                                 "unknown design format")),
    ("bad_roots", {**_DESIGN, "controller": {"gain": 1.0, "zeros": [[1.0]], "poles": []}},
     False, ("key 'controller'", "[re, im] pairs")),
    ("digital_for_continuous", {**_DESIGN, "sampling_period": 0.001}, False,
     ("key 'sampling_period'", "a digital design (T = 0.001 s)", "continuous design")),
    ("continuous_for_digital", _DESIGN, True,
     ("key 'sampling_period'", "a continuous design", "T = 0.001 s")),
    ("other_period", {**_DESIGN, "sampling_period": 0.002,
                      "controller": {"gain": 0.5, "zeros": [[0.9, 0.0]],
                                     "poles": [[0.5, 0.0]]}}, True,
     ("key 'sampling_period'", "0.002 s", "T = 0.001 s")),
])
def test_synth_start_bad_input(what, content, sampled, fragments, tmp_path, monkeypatch,
                               capsys):
    import json

    monkeypatch.chdir(tmp_path)
    spec = _base_spec(tmp_path, sampled)
    start = tmp_path / f"{what}.json"
    if content is not None:
        start.write_text(content if isinstance(content, str) else json.dumps(content))
    before = sorted(p.name for p in tmp_path.iterdir())
    out = tmp_path / "out"
    status = main(["synth", str(spec), "--start", str(start), "--out", str(out),
                   "--jobs", "1"])
    captured = capsys.readouterr()
    assert status == 2 and captured.out == ""
    lines = captured.err.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("qftsynth: error: ") and \
        "Traceback" not in captured.err
    assert str(start) in lines[0]
    for fragment in fragments:
        assert fragment in lines[0], (fragment, lines[0])
    assert not out.exists()
    assert sorted(p.name for p in tmp_path.iterdir()) == before

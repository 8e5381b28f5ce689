"""qftsynth: automatic robust controller synthesis by Quantitative Feedback Theory.

Pipeline, one module a stage: spec (TOML) → Problem → templates → bounds →
loop shaping → prefilter → verification → design.json, report, figures.
"""

from .bounds import Bounds, Infeasibility, bounds
from .design import Design, load_design
from .errors import InfeasibleError, QFTError, SpecError
from .export import matlab_script, write_matlab
from .general import FamilyTF, GeneralTerms
from .plant import CallablePlant, ExpressionPlant, Parameter, PlantFamily
from .problem import (
    ControllerStructure,
    DigitalLoop,
    HandDesign,
    PrefilterStructure,
    Problem,
    Sampling,
    Spec,
    VerificationSampling,
)
from .simulate import NonlinearPlant, Simulation, simulate
from .spec import discretize, load_spec, loads_spec
from .statespace import StateSpacePlant
from .synth import Synthesis, SynthOptions, run_synthesis, synthesize
from .templates import Templates, templates
from .tf import ZPK
from .verify import Report, SpecCheck, verify
from .worstcase import BoxSearch, BoxSearchOptions, BoxWorstCase, PoleWorstCase, search_box

__all__ = [
    "Bounds",
    "BoxSearch",
    "BoxSearchOptions",
    "BoxWorstCase",
    "Design",
    "Report",
    "SpecCheck",
    "CallablePlant",
    "ControllerStructure",
    "DigitalLoop",
    "ExpressionPlant",
    "FamilyTF",
    "GeneralTerms",
    "HandDesign",
    "Infeasibility",
    "InfeasibleError",
    "Parameter",
    "PlantFamily",
    "PoleWorstCase",
    "PrefilterStructure",
    "NonlinearPlant",
    "Problem",
    "QFTError",
    "Sampling",
    "Simulation",
    "Spec",
    "SpecError",
    "StateSpacePlant",
    "SynthOptions",
    "Synthesis",
    "Templates",
    "VerificationSampling",
    "ZPK",
    "bounds",
    "discretize",
    "load_design",
    "load_spec",
    "loads_spec",
    "matlab_script",
    "simulate",
    "run_synthesis",
    "search_box",
    "synthesize",
    "templates",
    "verify",
    "write_matlab",
]

"""qftsynth: automatic robust controller synthesis by Quantitative Feedback Theory.

Pipeline, one module a stage: spec (TOML) → Problem → templates → bounds →
loop shaping → prefilter → verification → design.json, report, figures.
"""

from .analysis.certificate import Report, SpecCheck
from .analysis.mlcertificate import MultiLoopReport
from .analysis.multiloop import verify_multiloop
from .analysis.simulate import NonlinearPlant, Simulation, simulate
from .analysis.verify import verify
from .analysis.worstcase import BoxSearch, BoxSearchOptions, BoxWorstCase, PoleWorstCase, search_box
from .errors import InfeasibleError, QFTError, SpecError
from .io.export import matlab_script, write_matlab
from .io.spec import discretize, load_spec, loads_spec
from .lti.tf import ZPK
from .model.design import Design, MultiDesign, load_design
from .model.general import FamilyTF, GeneralTerms
from .model.mimo import MatrixPlant, StateSpaceMatrixPlant, TransferMatrixPlant
from .model.multiloop import Cascade, LoopSpec, MultiHandDesign, MultiLoopProblem
from .model.plant import CallablePlant, ExpressionPlant, Parameter, PlantFamily
from .model.problem import (
    ControllerStructure,
    DigitalLoop,
    HandDesign,
    PrefilterStructure,
    Problem,
    Sampling,
    Spec,
    VerificationSampling,
)
from .model.statespace import StateSpacePlant
from .qft.bounds import Bounds, Infeasibility, bounds
from .qft.templates import Templates, templates
from .synthesis.lowerbound import KhfLowerBound, LowerBoundOptions, khf_lower_bound
from .synthesis.multiloop import MultiSynthesis
from .synthesis.options import Synthesis, SynthOptions
from .synthesis.run import run_synthesis, synthesize

__all__ = [
    "Bounds",
    "BoxSearch",
    "BoxSearchOptions",
    "BoxWorstCase",
    "Cascade",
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
    "KhfLowerBound",
    "LowerBoundOptions",
    "LoopSpec",
    "MatrixPlant",
    "MultiDesign",
    "MultiHandDesign",
    "MultiLoopProblem",
    "MultiLoopReport",
    "MultiSynthesis",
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
    "StateSpaceMatrixPlant",
    "StateSpacePlant",
    "SynthOptions",
    "Synthesis",
    "Templates",
    "TransferMatrixPlant",
    "VerificationSampling",
    "ZPK",
    "bounds",
    "discretize",
    "khf_lower_bound",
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
    "verify_multiloop",
    "write_matlab",
]

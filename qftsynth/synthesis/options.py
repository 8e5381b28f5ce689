"""The synthesizer's options and its result."""

from __future__ import annotations

from dataclasses import dataclass, field

from ..analysis.certificate import Report
from ..model.design import Design
from ..model.problem import ControllerStructure
from ..qft.bounds import Bounds
from ..qft.templates import Templates
from .prefilter import PrefilterFit


@dataclass(frozen=True)
class SynthOptions:
    """Settings of the synthesizer (all have working defaults).

    seed, n_jobs : the global stage's Sobol scrambling and the random starts are drawn
        from ``seed``; the result is the same for the same seed and ``n_jobs``
        (joblib workers split the starts; 2 = both cores of the reference machine).
    time_limit : wall-time limit of the whole synthesis [s] (None: none); when it
        runs out the best design so far is verified and returned, and the design
        says which stages were cut short.
    margin_db : clearance from the bounds in the bounds stage [dB].
    n_starts, max_rounds : random NLP starts per controller sign besides the global
        stage's seeds (used when the screen found fewer than two basins, and when
        no start is feasible); dense-refinement rounds.
    hops : basin-hopping rounds after the first NLP starts (same condition), per
        two root coordinates of the structure (:func:`hop_budget`).
    global_points, global_seeds : root sets the global stage screens per sign (a
        scrambled Sobol sequence over the log-root box), and the distinct seeds
        it hands the NLP (:mod:`qftsynth.globalstage`).
    frequencies_above_decades : design frequencies continue above the check grid,
        3 per decade, up to this many decades above the root box's top: the
        region where the loop crosses over and rolls off must be bounded from the
        first round (without it a refinement can chase a peak ever higher).
    n_phase : phase grid of the bounds.
    field_phase_step_deg : phase step of the NLP's smooth bound field [deg] (each
        node takes the worst of the bound's nodes within ±1 of it; the solver's
        build time grows with the field's size: 0.5° cost toolbox_1 5 s a round).
    max_new_frequencies : failing peaks added per refinement round.
    frequencies_per_decade : log-spaced design frequencies added to the spec's.
    tracking_margin_db : the tracking band G is shaped on is narrowed by this
        much; ``retry_tracking_margin_db`` is the narrowing of a second pass, run
        when the first certified G but no prefilter fitted it.
    polish : reshape G (and, where F of the given structure does not fit, G and F
        together) on the sampled closed loops after the bounds stage.
    step_responses : simulate the returned design's family step responses (False:
        the report has none; the digital synthesis checks its w-plane result again
        in z, where a continuous simulation of the w-system means nothing). Step
        targets of a tracking spec are checked on them.
    step_rounds : rounds of shaping again on a narrowed tracking band when the
        design meets the frequency-domain specs but misses step targets.
    polish_margin_db, polish_tracking_margin_db : margins in the polish [dB] (the
        second is the room the G-alone polish leaves F).
    polish_rounds, polish_iterations : refinement rounds, and the work budget of each
        polish: IPOPT iterations summed over its rounds (counted in work, never in
        wall time, so that a loaded machine gets the same result; the user's
        ``time_limit`` alone caps the wall time).
    polish_prune_db, polish_prune_far_db : the polish drops a sampled point more
        than this far below its (spec, frequency) group's worst point, or below
        its limit, at the start [dB] (``inf``: every point).
    polish_handover_db : a bounds-stage G that fails by less than this (no
        unstable loop) is refined by the polish directly.
    stability_shift : closed-loop poles left of −shift·(lowest design frequency).
    widen_root_decades : when no controller of the structure meets the bounds with
        its roots in the default root box, the search runs again in a box this many
        decades wider at each end (0: never; a ``[controller] root_range`` is kept).
    shape_f_with_g : where F of the given structure does not fit the tracking band the
        polished G leaves, shape G and F together (False: keep the polished G with the
        best-fitting F; the step-target stage then shapes F against the targets).
    closest_controller : where no controller of the structure meets the specs, search
        for the closest one (False: return the search's best as it is; the step-target
        stage then shapes G on a looser band instead).
    lower_bound : seconds for the proven lower bound on khf after the synthesis
        (:mod:`qftsynth.synthesis.lowerbound`; 0, the API's default: not computed,
        design.json's ``khf_lower_bound_db`` null). ``qftsynth synth`` passes its
        ``--lower-bound`` (default ``LOWER_BOUND_SECONDS``, 20 s).
    start : a design to start from (an earlier design.json, ``qftsynth.load_design``):
        its controller is a start of the search like a hand design (when it has the
        spec's structure), its prefilter a start of F.
    """

    seed: int = 0
    n_jobs: int = 2
    time_limit: float | None = 300.0
    margin_db: float = 0.05
    n_starts: int = 2
    hops: int = 4
    global_points: int = 4096
    global_seeds: int = 6
    frequencies_above_decades: float = 1.0
    max_rounds: int = 15
    n_phase: int = 720
    field_phase_step_deg: float = 1.0
    max_new_frequencies: int = 8
    frequencies_per_decade: float = 8.0
    tracking_margin_db: float = 0.0
    retry_tracking_margin_db: float = 0.2
    polish: bool = True  # reshape G (and F) on the sampled closed loops themselves
    step_responses: bool = True
    step_rounds: int = 3
    # each 0.001 dB of room costs fip_paper about 0.06 dB of khf (its spread binds
    # where the band is 0.36 dB wide); the dense refinement handles the rest
    polish_margin_db: float = 0.001
    polish_tracking_margin_db: float = 0.0002  # room left for the prefilter [dB]
    polish_rounds: int = 8
    # work budget of one polish stage, IPOPT iterations over all its rounds (a round
    # takes at most 150 iterations for G alone, 300 for G and F together)
    polish_iterations: int = 2400
    polish_prune_db: float = 3.0
    polish_prune_far_db: float = 6.0
    # a bound-stage G failing by less goes to the polish (whose sampled loops see
    # the resonance between design frequencies that the bounds cannot): toolbox_1's
    # first G fails by 4.7 dB there and the polish certifies it in 4 rounds
    polish_handover_db: float = 6.0
    stability_shift: float = 0.01  # closed-loop poles left of −shift·min design ω
    widen_root_decades: float = 1.0
    shape_f_with_g: bool = True
    start: Design | None = None
    closest_controller: bool = True
    lower_bound: float = 0.0


@dataclass
class Synthesis:
    """Everything the synthesizer did.

    Attributes
    ----------
    design : Design
        Best design found (``certified`` in ``report``).
    report : Report
        Final dense verification.
    structure : ControllerStructure
        Structure of the returned controller.
    rounds : list of dict
        Per refinement round: frequencies, plants, best khf, what failed.
    timings : dict
        Wall time per stage [s].
    solver : dict
        Starts, feasible starts, IPOPT iterations.
    diagnosis : list of str
        Why the result is not certified (empty when it is).
    bounds, templates : final design bounds and templates.
    prefilter_fit : PrefilterFit or None
    """

    design: Design
    report: Report
    structure: ControllerStructure
    rounds: list[dict] = field(default_factory=list)
    timings: dict = field(default_factory=dict)
    solver: dict = field(default_factory=dict)
    diagnosis: list[str] = field(default_factory=list)
    bounds: Bounds | None = None
    templates: Templates | None = None
    prefilter_fit: PrefilterFit | None = None

    @property
    def certified(self) -> bool:
        return self.report.certified

    @property
    def cut_short(self) -> list[str]:
        """The stages the time limit cut short (design.json ``cut_short``; empty when the
        limit was not reached, and then the result does not depend on the machine)."""
        return list(self.design.extra.get("cut_short", []))

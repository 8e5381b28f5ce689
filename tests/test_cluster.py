"""The parallel stages on a dask cluster, through joblib's dask backend.

A ``distributed.LocalCluster`` of two worker processes stands in for a real
scheduler. Under ``joblib.parallel_config(backend="dask")`` the callable-plant
templates, the verification of a callable plant and the loop-shaping starts
must give what they give without a cluster (bit for bit), and the task log of
the cluster must show that the work ran in the worker processes.
"""

from __future__ import annotations

import dataclasses
import os
import re
from pathlib import Path

import control
import joblib
import numpy as np
import pytest

import qftsynth as qs
from qftsynth.model.plant import CallablePlant, Parameter, sample_parameters
from qftsynth.synthesis.loopshape import LoopShapeOptions, bound_fields, shape_loop
from qftsynth.synthesis.structure import controller_signs, stability_poly

distributed = pytest.importorskip("distributed")

EXAMPLES = Path(__file__).resolve().parents[1] / "examples"
PARAMS = [Parameter("k", 1.0, 10.0), Parameter("a", 1.0, 5.0), Parameter("b", 20.0, 30.0)]


# module-level factory: the workers unpickle it by reference (this module is on
# the sys.path the worker processes are spawned with)

def ss_factory(k: float, a: float, b: float) -> control.StateSpace:
    # x1' = -a x1 + x2, x2' = -b x2 + k u, y = x1  =>  y/u = k/((s+a)(s+b))
    return control.ss([[-a, 1.0], [0.0, -b]], [[0.0], [k]], [[1.0, 0.0]], [[0.0]])


def discrete_factory(k: float, a: float, b: float) -> control.TransferFunction:
    return control.tf([k], [1.0, -a / b], dt=0.1)


@pytest.fixture(scope="module")
def client():
    with distributed.LocalCluster(n_workers=2, threads_per_worker=1, processes=True,
                                  dashboard_address=None) as cluster, \
            distributed.Client(cluster) as c:
        yield c


def ran_on_workers(client, records: list[dict], name: str = "") -> set[str]:
    """Worker addresses of the recorded tasks whose key names ``name`` (any task if
    empty); each one is checked to be a worker process of ``client`` other than this
    one."""
    keys = [r["key"] if isinstance(r["key"], str) else str(r["key"]) for r in records]
    workers = {r["worker"] for r, k in zip(records, keys, strict=True) if name in k}
    pids = client.run(os.getpid)
    assert workers <= set(pids)
    assert os.getpid() not in {pids[w] for w in workers}
    return workers


def same_fields(a, b) -> bool:
    """Dataclasses equal field by field (arrays bit for bit)."""
    for f in dataclasses.fields(a):
        x, y = getattr(a, f.name), getattr(b, f.name)
        if isinstance(x, np.ndarray):
            if not np.array_equal(x, y, equal_nan=True):
                return False
        elif x != y:
            return False
    return True


def callable_problem(sampling: int = 5) -> qs.Problem:
    return qs.Problem("cluster", CallablePlant(ss_factory, PARAMS),
                      (qs.Spec.stability(1.2),), np.logspace(-1, 2, 25),
                      sampling=qs.Sampling("grid", sampling))


def test_templates_of_a_callable_plant_equal_the_serial_ones(client):
    problem = callable_problem()
    serial = qs.templates(problem, n_jobs=1)
    with joblib.parallel_config(backend="dask"), \
            distributed.get_task_stream(client) as log:
        on_cluster = qs.templates(problem, n_jobs=2)
        every_worker = qs.templates(problem, n_jobs=-1)
    np.testing.assert_array_equal(on_cluster.response, serial.response)
    np.testing.assert_array_equal(every_worker.response, serial.response)
    np.testing.assert_array_equal(on_cluster.parameters, serial.parameters)
    assert on_cluster.nominal_index == serial.nominal_index
    assert len(ran_on_workers(client, log.data, "_callable_chunk")) == 2


def test_a_bad_factory_on_the_cluster_raises_the_same_spec_error(client):
    problem = qs.Problem("cluster", CallablePlant(discrete_factory, PARAMS),
                         (qs.Spec.stability(1.2),), np.logspace(-1, 2, 5),
                         sampling=qs.Sampling("grid", 3))
    with pytest.raises(qs.SpecError) as serial:
        qs.templates(problem, n_jobs=1)
    with joblib.parallel_config(backend="dask"), \
            pytest.raises(qs.SpecError) as on_cluster:
        qs.templates(problem, n_jobs=2)
    # the first chunk to fail names its own first sample (as on loky): the sample
    # may differ from the serial one, the message does not
    def sample_removed(exc) -> str:
        return re.sub(r"\(k=[^)]*\)", "(...)", str(exc.value))
    assert "discrete-time" in str(on_cluster.value)
    assert sample_removed(on_cluster) == sample_removed(serial)


def test_verification_of_a_callable_plant_equals_the_serial_one(client):
    spec = qs.load_spec(EXAMPLES / "toolbox_1.toml")
    problem = qs.Problem("cluster", CallablePlant(ss_factory, PARAMS), spec.specs,
                         spec.design_omega, sampling=qs.Sampling("grid", 4))
    hand = spec.hand_design("manual")
    design = qs.Design(hand.controller, hand.prefilter, problem="cluster", name="manual")
    # a small check grid and plant set: the default ones take seconds serially
    grid = dict(omega=np.logspace(-1, 3, 200), values=sample_parameters(PARAMS, "grid", 6),
                time_domain=False, box_search=False)
    serial = qs.verify(problem, design, n_jobs=1, **grid)
    with joblib.parallel_config(backend="dask"), \
            distributed.get_task_stream(client) as log:
        on_cluster = qs.verify(problem, design, n_jobs=2, **grid)
    assert len(on_cluster.checks) == len(serial.checks) == 3
    for got, want in zip(on_cluster.checks, serial.checks, strict=True):
        assert same_fields(got, want)
    np.testing.assert_array_equal(on_cluster.max_pole_real, serial.max_pole_real)
    assert ran_on_workers(client, log.data, "_callable_chunk")


def test_bounds_over_frequencies_on_the_cluster_equal_the_serial_ones(client):
    # bounds ask joblib for threads (prefer="threads"), a hint that an explicitly
    # configured backend overrides: the frequencies go to the cluster too
    problem = qs.load_spec(EXAMPLES / "toolbox_1.toml")
    tpl = qs.templates(problem)
    serial = qs.bounds(problem, tpl, n_phase=72, n_jobs=1)
    with joblib.parallel_config(backend="dask"), \
            distributed.get_task_stream(client) as log:
        on_cluster = qs.bounds(problem, tpl, n_phase=72, n_jobs=2)
    np.testing.assert_array_equal(on_cluster.forbidden, serial.forbidden)
    assert ran_on_workers(client, log.data)


def _toolbox1_search():
    """shape_loop as the bound rounds call it, on toolbox_1 at its four design
    frequencies with a coarse phase grid (each start takes a fraction of a second)."""
    problem = qs.load_spec(EXAMPLES / "toolbox_1.toml")
    n_phase = 72
    bnd = qs.bounds(problem, qs.templates(problem), n_phase=n_phase)
    structure = problem.controller
    signs, _ = controller_signs(problem, structure)
    stab = [stability_poly(problem, problem.plant.nominal_values(), structure)]
    fields = bound_fields(bnd, phase_step_deg=360.0 / n_phase, dilation_deg=0.0)

    def search(**options):
        return shape_loop(structure, signs, fields, bnd.nominal_response, stab,
                          LoopShapeOptions(seed=0, **options),
                          w_range=(problem.design_omega.min(), problem.design_omega.max()))
    return search


def _solutions(cands) -> list[tuple]:
    """Everything of a candidate but its wall time, in start order."""
    return sorted((c.start, c.sign, tuple(c.x), c.status, c.iterations, c.min_margin_db,
                   c.nominal_stable) for c in cands)


def test_loop_shaping_starts_on_the_cluster_give_the_same_candidates(client):
    search = _toolbox1_search()
    # (shape_loop gives a worker three starts or hops at least: six for two workers)
    # without basin hopping each start is solved alone: the split does not matter
    serial = search(n_jobs=1, n_starts=6, hops=0)
    # with it, each chunk hops from its own seed: the same n_jobs gives the same result
    loky = search(n_jobs=2, n_starts=3, hops=3)
    with joblib.parallel_config(backend="dask"), \
            distributed.get_task_stream(client) as log:
        no_hops = search(n_jobs=2, n_starts=6, hops=0)
        hops = search(n_jobs=2, n_starts=3, hops=3)
    assert len(serial) == 6 and any(c.feasible for c in serial)
    assert _solutions(no_hops) == _solutions(serial)
    assert len(hops) == 5 and _solutions(hops) == _solutions(loky)
    batches = [r for r in log.data if "_solve_batch" in str(r["key"])]
    assert len(batches) == 4  # two chunks in each search
    assert len(ran_on_workers(client, batches, "_solve_batch")) == 2

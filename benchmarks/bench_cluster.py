"""What a dask cluster costs against loky: callable-plant templates and NLP starts.

Two parallel stages, each timed serially (``n_jobs=1``), on joblib's default
loky backend (``n_jobs=2``) and on a ``distributed.LocalCluster`` of 2 worker
processes of 1 thread each through joblib's dask backend (``n_jobs=2``,
``joblib.parallel_config(backend="dask")``), in the same run, runs
interleaved, best of ``--repeat``. Besides the wall time, the CPU time of
this process and all its child processes (the loky workers, the cluster's
worker processes) is measured, and its system part: what a backend costs in
work, which the wall time shows only on an otherwise idle machine.

* templates of the 40-state flexible chain of ``bench_templates.py``
  (a module-level ``control.StateSpace`` factory, 8^3 grid + nominal);
* ``qftsynth.synthesis.loopshape.shape_loop`` on examples/toolbox_1.toml at the design
  frequencies and phase grid the bound rounds use (``--starts`` starts, no
  basin hopping, so that every split gives the same candidates).

Two more clusters: one whose workers do not get distributed's default
``MALLOC_TRIM_THRESHOLD_=65536`` (with it glibc no longer adapts its mmap
threshold, and IPOPT's large work arrays are mapped and unmapped at every
allocation: system CPU time), and one worker process with 2 threads (two
solves share one process).

The one-off costs are printed apart: starting the loky workers, starting the
cluster, the first task on it. Other jobs may share the cores: the load
average is printed before and after (at a load above the number of cores the
wall-time speed-ups say little; the CPU times still compare the backends).

Run: python benchmarks/bench_cluster.py [--repeat 2] [--starts 6]
"""

from __future__ import annotations

import argparse
import contextlib
import os
import pickle
import shlex
import sys
import time
from pathlib import Path

import joblib
import numpy as np
import psutil
from bench_templates import problem

import qftsynth as qs
from qftsynth.qft.templates import plant_samples
from qftsynth.synthesis.loopshape import LoopShapeOptions, bound_fields, shape_loop
from qftsynth.synthesis.options import SynthOptions
from qftsynth.synthesis.prepare import design_frequencies
from qftsynth.synthesis.structure import controller_signs, stability_poly

EXAMPLES = Path(__file__).resolve().parents[1] / "examples"


def toolbox1_search(n_starts: int):
    """(search(n_jobs), bytes of bound fields each chunk is sent): shape_loop as
    the bound rounds call it in its first round."""
    prob = qs.load_spec(EXAMPLES / "toolbox_1.toml")
    opts = SynthOptions()
    values, _, _ = plant_samples(prob)
    omega = design_frequencies(prob, opts.frequencies_per_decade)
    tpl = qs.templates(prob, omega, values=values)
    bnd = qs.bounds(prob, tpl, n_phase=opts.n_phase)
    structure = prob.controller
    signs, _ = controller_signs(prob, structure)
    stab = [stability_poly(prob, prob.plant.nominal_values(), structure)]
    fields = bound_fields(bnd, phase_step_deg=opts.field_phase_step_deg, dilation_deg=0.0)
    w_range = (prob.design_omega.min(), prob.design_omega.max())

    def search(n_jobs: int):
        return shape_loop(structure, signs, fields, bnd.nominal_response, stab,
                          LoopShapeOptions(n_starts=n_starts, seed=0, hops=0, n_jobs=n_jobs),
                          w_range=w_range)
    return search, len(pickle.dumps(fields)), omega.size


def cpu_seconds() -> np.ndarray:
    """(user, system) CPU time [s] of this process and its live descendants."""
    me = psutil.Process()
    total = np.zeros(2)
    for proc in [me, *me.children(recursive=True)]:
        try:
            t = proc.cpu_times()
        except psutil.NoSuchProcess:
            continue
        total += (t.user, t.system)
    return total


def best_runs(fns, repeat: int) -> list[tuple[float, np.ndarray, object]]:
    """(best wall time, (user, system) CPU time of all processes in the run with the
    least, result) of each function, runs interleaved so that each gets the same
    share of the machine's other load."""
    best = [(np.inf, np.full(2, np.inf), None)] * len(fns)
    for _ in range(repeat):
        for i, fn in enumerate(fns):
            t0, c0 = time.perf_counter(), cpu_seconds()
            out = fn()
            wall, cpu = time.perf_counter() - t0, cpu_seconds() - c0
            best[i] = (min(wall, best[i][0]),
                       cpu if cpu.sum() < best[i][1].sum() else best[i][1], out)
    return best


def solutions(cands) -> list[tuple]:
    return sorted((c.start, tuple(c.x), c.status, c.iterations) for c in cands)


@contextlib.contextmanager
def local_cluster(n_workers: int, threads: int, trim: bool):
    """A Client on a fresh LocalCluster. ``trim=False`` leaves MALLOC_TRIM_THRESHOLD_
    out of the workers' environment (distributed sets it to 65536 by default). This
    process's environment is restored as soon as the workers are up: the nanny writes
    the variables it sets for its workers into it, and every process started later
    (the next cluster's workers) would inherit them."""
    import dask
    import distributed

    saved = dict(os.environ)
    environ = {"distributed.nanny.pre-spawn-environ.MALLOC_TRIM_THRESHOLD_": None} \
        if not trim else {}
    with dask.config.set(environ), \
            distributed.LocalCluster(n_workers=n_workers, threads_per_worker=threads,
                                     processes=True, dashboard_address=None) as cluster, \
            distributed.Client(cluster, set_as_default=False) as client:
        os.environ.clear()
        os.environ.update(saved)
        # (a lambda: os.environ.get itself would be pickled with this process's mapping)
        got = client.run(lambda: os.environ.get("MALLOC_TRIM_THRESHOLD_"))
        assert all((v is not None) == trim for v in got.values()), got
        yield client


def on(client, fn):
    """fn run on ``client``'s cluster through joblib's dask backend (None: joblib's
    default backend, loky)."""
    def run():
        if client is None:
            return fn()
        with joblib.parallel_config(backend="dask", client=client):
            return fn()
    return run


def row(stage: str, label: str, wall: float, cpu: np.ndarray, serial: float,
        same: bool) -> None:
    print(f"{stage:<30} {label:<32} {wall:>9.2f} {serial / wall:>8.2f}x {cpu.sum():>8.2f} "
          f"{cpu[1]:>8.2f} {str(same):>9}")


RUNS = (  # (label, None for loky or (workers, threads per worker, MALLOC_TRIM_THRESHOLD_ set))
    ("loky, n_jobs=2", None),
    ("dask 2 procs x 1 thread", (2, 1, True)),
    ("dask 2 x 1, trim threshold unset", (2, 1, False)),
    ("dask 1 proc x 2 threads, unset", (1, 2, False)),
)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--points", type=int, default=8,
                        help="grid points per uncertain parameter of the chain (3 parameters)")
    parser.add_argument("--freqs", type=int, default=50, help="frequencies of the templates")
    parser.add_argument("--starts", type=int, default=6,
                        help="NLP starts of shape_loop (it gives a worker three at least)")
    parser.add_argument("--repeat", type=int, default=2, help="runs per timing (best kept)")
    args = parser.parse_args()

    import dask
    import distributed

    print("$ " + shlex.join([os.path.relpath(sys.executable), *sys.argv]))
    print(f"python {sys.version.split()[0]}, numpy {np.__version__}, joblib "
          f"{joblib.__version__}, dask {dask.__version__}, distributed "
          f"{distributed.__version__}, {os.cpu_count()} CPUs, load average "
          f"{os.getloadavg()[0]:.2f}")
    # shape_loop sends its bound fields with each chunk (tens of MB at synth's
    # 720-node phase grid); distributed warns above 10 MB per graph
    dask.config.set({"distributed.admin.large-graph-warning-threshold": "1GB"})

    chain = problem("auto", args.freqs, args.points)
    search, field_bytes, n_freq = toolbox1_search(args.starts)
    small = problem("auto", args.freqs, 2)
    t0 = time.perf_counter()
    qs.templates(small, n_jobs=2)  # starts the loky workers before any nanny runs
    cold_loky = time.perf_counter() - t0

    with contextlib.ExitStack() as stack:
        clients, started = [], []
        for _, spec in RUNS:
            t0 = time.perf_counter()
            clients.append(None if spec is None else stack.enter_context(local_cluster(*spec)))
            started.append(time.perf_counter() - t0)
        t0 = time.perf_counter()
        for client in clients[1:]:  # the workers' imports
            on(client, lambda: qs.templates(small, n_jobs=2))()
        cold_dask = (time.perf_counter() - t0) / (len(clients) - 1)
        logs = [stack.enter_context(distributed.get_task_stream(c)) for c in clients[1:]]

        header = (f"{'stage':<30} {'run':<32} {'wall [s]':>9} {'speed-up':>9} "
                  f"{'CPU [s]':>8} {'sys [s]':>8} {'identical':>9}")
        print()
        print(header)
        print("-" * len(header))
        tpl = best_runs([lambda: qs.templates(chain, n_jobs=1)]
                        + [on(c, lambda: qs.templates(chain, n_jobs=2)) for c in clients],
                        args.repeat)
        nlp = best_runs([lambda: search(1)] + [on(c, lambda: search(2)) for c in clients],
                        args.repeat)
    labels = ["n_jobs=1"] + [label for label, _ in RUNS]
    stage = f"templates {chain.plant.lti(chain.plant.nominal_values()).nstates}-state, " \
            f"{tpl[0][2].n_plants}x{args.freqs}"
    for (wall, cpu, out), label in zip(tpl, labels, strict=True):
        row(stage, label, wall, cpu, tpl[0][0],
            np.array_equal(out.response, tpl[0][2].response))
    stage = f"shape_loop {args.starts} starts, {n_freq} freqs"
    for (wall, cpu, out), label in zip(nlp, labels, strict=True):
        row(stage, label, wall, cpu, nlp[0][0], solutions(out) == solutions(nlp[0][2]))

    nlp_tasks = [[r for r in log.data if "_solve_batch" in str(r["key"])] for log in logs]
    print(f"\ntasks run on each cluster: {[len(log.data) for log in logs]}, of which chunks "
          f"of starts {[len(t) for t in nlp_tasks]}, on "
          f"{[len({r['worker'] for r in t}) for t in nlp_tasks]} worker processes")
    print(f"bound fields sent with each chunk of starts: {field_bytes / 2**20:.1f} MiB")
    print(f"one-off: first loky call {cold_loky:.2f} s (starts the workers); LocalCluster "
          f"start {max(started):.2f} s, first dask call {cold_dask:.2f} s")
    print(f"load average after: {os.getloadavg()[0]:.2f}")


if __name__ == "__main__":
    main()

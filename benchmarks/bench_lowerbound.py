"""The lower bound's search speed and the bound it reaches in a given time.

    taskset -c 1 nice -n 5 python benchmarks/bench_lowerbound.py [--only STEM ...]
        [--seconds 20 10] [--hog] [--against REV] [--from-relaxed]
        [--dir benchmarks/corpus]

For each problem (default: the corpus rows nearest the median gap and the
undecided ones) runs :func:`qftsynth.khf_lower_bound` on the spec's root box
(``Problem.root_range``, the box the synthesizer searches first) with the
incumbent of the ``reference.json`` entry when it is certified (else none: no
pruning), once per ``--seconds``, each in a child process. Printed per run: the
root coordinates, the seconds of the tables and of the search, the boxes bounded
and boxes per second of search, the bound (dB), the relaxation's best point
(dB), whether the search finished, and the incumbent's gap above the bound.

``--from-relaxed``: after each bound, the synthesizer on the problem with the
relaxation's best root set fixed (``[controller] fixed``, only the gain and the
prefilter left to it), printed: certified or not and its khf. A certified
design there below the synthesized one would be a search improvement; one
well above says the relaxation's best point is far from any design.

``--hog``: a busy process pinned to the same CPUs as the run, started before
each run and ended after it (by its pid): the bound gets about half of the core,
as on the shared machine. ``--against REV``: the same runs from a git worktree
of commit REV (made in a temporary folder, removed after), printed beside, with
the ratio of boxes per second (this commit / REV), measured in the same session.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
DEFAULT = ["horowitz_sidi_dcmotor", "purohit_fopdt_delay", "dycops_dcmotor_fourth_order",
           "nataraj_tharewal_dcmotor_houpis", "nataraj_tharewal_desalination",
           "purohit_maglev_unstable_pid"]


def measure(stem: str, folder: Path, seconds: float, from_relaxed: bool = False) -> dict:
    """One bound (in this process): the row's figures."""
    import qftsynth as qs
    from qftsynth.synthesis.lowerbound import LowerBoundOptions, khf_lower_bound

    problem = qs.load_spec(folder / f"{stem}.toml")
    ref_path = folder / "reference.json"
    ref = json.loads(ref_path.read_text())["problems"].get(stem, {}) \
        if ref_path.exists() else {}
    inc = float(ref["khf_db"]) if ref.get("certified") and \
        tuple(ref.get("root_box", ())) == tuple(problem.root_range) else None
    t0 = time.perf_counter()
    got = khf_lower_bound(problem, options=LowerBoundOptions(seconds=seconds,
                                                             incumbent_db=inc))
    wall = time.perf_counter() - t0
    d = problem.controller.n_zeros + problem.controller.n_poles - \
        problem.controller.integrators
    out = {"stem": stem, "coords": int(d), "seconds": seconds, "wall": wall,
           "tables": got.table_seconds, "boxes": got.boxes, "bound": got.db,
           "relaxed": got.relaxed_db, "finished": got.finished, "incumbent": inc}
    if from_relaxed and got.relaxed_point is not None:
        out["fixed"] = synthesize_fixed(folder / f"{stem}.toml", problem, got.relaxed_point)
    return out


def synthesize_fixed(path: Path, problem, point: dict) -> dict:
    """The synthesizer with the controller's roots fixed at ``point`` (design.json's
    ``relaxed_optimum``): the spec file's ``[controller]`` table replaced by
    ``fixed = {gain = ±1, zeros, poles}``."""
    import numpy as np

    import qftsynth as qs
    from qftsynth.synthesis.options import SynthOptions
    from qftsynth.synthesis.parametrization import Parametrization
    from qftsynth.synthesis.run import run_synthesis

    g = Parametrization(problem.controller, point["sign"]).to_zpk(np.array(point["x"]))
    text = path.read_text()
    head, tail = text.split("[controller]", 1)
    rest = tail.split("\n[", 1)
    after = "\n[" + rest[1] if len(rest) > 1 else ""

    def roots(r):
        return ", ".join(f"[{v.real:.12g}, {v.imag:.12g}]" if abs(v.imag) > 0 else
                         f"{v.real:.12g}" for v in r if v.imag >= 0)

    def pairs_ok(r):
        return all(abs(v.imag) == 0 for v in r)

    if not (pairs_ok(g.zeros) and pairs_ok(g.poles)):
        return {"note": "complex roots: not done"}
    ctrl = (f"[controller]\nfixed = {{ gain = {1.0 if g.gain > 0 else -1.0}, "
            f"zeros = [{roots(g.zeros)}], poles = [{roots(g.poles)}] }}\n")
    fixed = qs.loads_spec(head + ctrl + after)
    res = run_synthesis(fixed, options=SynthOptions(n_jobs=1, lower_bound=0.0))
    return {"relaxed_controller": g.describe(), "certified": bool(res.certified),
            "khf_db": float(res.design.khf_db)}


def run_child(stem: str, folder: Path, seconds: float, pythonpath: str | None,
              hog: bool, from_relaxed: bool = False) -> dict:
    env = dict(os.environ)
    if pythonpath:
        env["PYTHONPATH"] = pythonpath
    cmd = [sys.executable, str(Path(__file__).resolve()), "--child", stem,
           "--dir", str(folder), "--seconds", str(seconds)] + \
        (["--from-relaxed"] if from_relaxed else [])
    busy = None
    if hog:  # the same CPUs as this process: it takes about half of them
        busy = subprocess.Popen([sys.executable, "-c", "while True: pass"])
    try:
        out = subprocess.run(cmd, env=env, capture_output=True, text=True, check=True,
                             cwd=pythonpath or ROOT)
    finally:
        if busy is not None:
            busy.kill()
            busy.wait()
    return json.loads(out.stdout.strip().splitlines()[-1])


def row(r: dict, ratio: str = "") -> str:
    search = max(r["wall"] - r["tables"], 1e-9)
    bound = "-" if r["bound"] is None else f"{r['bound']:.2f}"
    relaxed = "-" if r["relaxed"] is None else f"{r['relaxed']:.2f}"
    gap = "-" if r["bound"] is None or r["incumbent"] is None else \
        f"{r['incumbent'] - r['bound']:+.2f}"
    return (f"| {r['stem']} | {r['coords']} | {r['seconds']:g} | {r['tables']:.1f} | "
            f"{search:.1f} | {r['boxes']} | {r['boxes'] / search:.0f}{ratio} | {bound} | "
            f"{relaxed} | {'yes' if r['finished'] else 'no'} | {gap} |")


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--only", nargs="*", default=None)
    ap.add_argument("--seconds", nargs="*", type=float, default=[20.0, 10.0])
    ap.add_argument("--dir", default=str(ROOT / "benchmarks" / "corpus"))
    ap.add_argument("--hog", action="store_true")
    ap.add_argument("--against", default=None)
    ap.add_argument("--from-relaxed", action="store_true")
    ap.add_argument("--child", default=None)
    args = ap.parse_args(argv)
    folder = Path(args.dir).resolve()
    if args.child:
        print(json.dumps(measure(args.child, folder, args.seconds[0], args.from_relaxed)))
        return 0
    stems = args.only or DEFAULT
    old_tree = None
    if args.against:
        old_tree = tempfile.mkdtemp(prefix="lb-against-")
        subprocess.run(["git", "-C", str(ROOT), "worktree", "add", "--detach", old_tree,
                        args.against], check=True, capture_output=True)
    head = subprocess.run(["git", "-C", str(ROOT), "rev-parse", "--short", "HEAD"],
                          capture_output=True, text=True).stdout.strip()
    print(f"commit {head}" + (f" against {args.against}" if args.against else "") +
          (", with a busy process on the same CPUs" if args.hog else ""))
    print("| problem | coords | s | tables s | search s | boxes | boxes/s | bound dB | "
          "relaxed dB | finished | incumbent above dB |")
    print("|---|---|---|---|---|---|---|---|---|---|---|")
    fixed: list[tuple[str, dict]] = []
    try:
        for stem in stems:
            for sec in args.seconds:
                new = run_child(stem, folder, sec, None, args.hog, args.from_relaxed)
                if "fixed" in new:
                    fixed.append((stem, new["fixed"]))
                if old_tree is None:
                    print(row(new), flush=True)
                    continue
                old = run_child(stem, folder, sec, old_tree, args.hog)
                rate = (new["boxes"] / max(new["wall"] - new["tables"], 1e-9)) / \
                    max(old["boxes"] / max(old["wall"] - old["tables"], 1e-9), 1e-9)
                print(row(new, f" ({rate:.1f}x)"), flush=True)
                print(row(dict(old, stem=f"{stem} at {args.against}")), flush=True)
        for stem, got in fixed:
            print(f"{stem}: the relaxation's best root set "
                  f"{got.get('relaxed_controller', '')} fixed: " +
                  (got["note"] if "note" in got else
                   f"{'certified' if got['certified'] else 'not certified'}, "
                   f"khf {got['khf_db']:.2f} dB"))
    finally:
        if old_tree is not None:
            subprocess.run(["git", "-C", str(ROOT), "worktree", "remove", "--force",
                            old_tree], capture_output=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())

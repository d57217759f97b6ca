#!/usr/bin/env python3
"""The long fuzz run: the properties of tests/test_fuzz_*.py with many more examples and a random seed.

    .venv/bin/python scripts/fuzz.py                       # 2000 examples per target, a random seed
    .venv/bin/python scripts/fuzz.py --examples 20000 --seed 7 --targets capture-v2,config
    .venv/bin/python scripts/fuzz.py --subprocess 50       # and 50 end-to-end runs of the real command

Every target checks what ``make test`` checks (a documented exit code, one line on stderr naming the
file, no traceback, exit 2 within 2 s of CPU; a solver never returns a non-finite TCP), and prints a
tally of exit codes so that one can see the mutations reach the solver too. On a failure Hypothesis
prints the shrunk example and the seed to reproduce it; the script exits 1.
"""

from __future__ import annotations

import argparse
import collections
import json
import random
import subprocess
import sys
import tempfile
import time
import traceback
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path[:0] = [str(ROOT), str(ROOT / "tests")]

import fuzz_docs as fd  # noqa: E402
from hypothesis import HealthCheck, given, seed, settings  # noqa: E402
from hypothesis import strategies as st  # noqa: E402

CONFIGS = ("mock.yaml", "ur5e-sim.yaml", "canopen-sim.yaml")


def _settings(examples: int) -> settings:
    return settings(max_examples=examples, database=None, deadline=None, derandomize=False, print_blob=True,
                    suppress_health_check=list(HealthCheck))


def _capture_target(base: dict, workdir: Path, tally: collections.Counter, splice: bool = False):
    path = workdir / "capture.json"

    @given(data=st.data())
    def target(data) -> None:
        if splice:
            doc = data.draw(fd.text_splices(json.dumps(base)))
        else:
            doc = data.draw(fd.mutations(base)).apply(base)
            if data.draw(st.booleans()) and isinstance(doc, dict) and fd.all_paths(doc):
                doc = data.draw(fd.mutations(doc)).apply(doc)
        fd.write_json(path, doc)
        method = data.draw(st.sampled_from(["bundle", "bundle", "paper"]))
        outcome = fd.run_main(["solve", str(path), "--method", method])
        tally[outcome.code] += 1
        fd.check_outcome(outcome, str(path))

    return target


def _mutated_config_target(name: str, workdir: Path, tally: collections.Counter, argv: list[str], judge):
    """A hypothesis target: the named config mutated (its storage kept in ``workdir``), then ``tcpcal argv
    --config <it>`` in-process; ``judge(outcome, path)`` asserts what a clean answer is."""
    base = fd.config_doc(name)
    storage = {"capture_dir": str(workdir / "runs"), "history_db": str(workdir / "history.sqlite")}
    path = workdir / "cell.yaml"

    @given(data=st.data())
    def target(data) -> None:
        doc = data.draw(fd.mutations(base, skip=("storage",))).apply(base)
        if isinstance(doc, dict):
            doc = {**doc, "storage": storage}
        fd.write_yaml(path, doc)
        outcome = fd.run_main([*argv, "--config", str(path)])
        tally[outcome.code] += 1
        judge(outcome, str(path))

    return target


def _config_target(name: str, workdir: Path, tally: collections.Counter):
    """Mutated shipped configs read by ``tcpcal history``: they load, or one clean line and exit 2."""
    return _mutated_config_target(name, workdir, tally, ["history", "--json"],
                                  lambda outcome, path: fd.check_outcome(outcome, path, exits={0, 2}))


def _judge_calibrate(outcome, path: str) -> None:
    assert "Traceback" not in outcome.stderr and "internal error" not in outcome.stderr, outcome.stderr
    assert outcome.code in {0, 2, 3, 4, 5}, (outcome.code, outcome.stderr)
    if outcome.code == 2:
        fd.check_outcome(outcome, path, exits={2})


def _calibrate_target(workdir: Path, tally: collections.Counter):
    """Mutated mock-cell configs through a whole simulated run: configs that load must run or fail cleanly."""
    return _mutated_config_target("mock.yaml", workdir, tally, ["calibrate", "--no-write"], _judge_calibrate)


def _solver_target(tally: collections.Counter):
    import numpy as np
    from test_fuzz_solver import observations

    from app.errors import TcpcalError
    from app.solvers import get_solver, non_finite_part

    @given(obs=observations(), method=st.sampled_from(["bundle", "paper"]))
    def target(obs, method) -> None:
        try:
            result = get_solver(method)(obs)
        except TcpcalError as exc:
            tally[exc.exit_code] += 1
            return
        tally[0] += 1
        assert non_finite_part(result) is None and np.all(np.isfinite(result.tcp_m)), result

    return target


def _subprocess_runs(count: int, workdir: Path, rng: random.Random) -> collections.Counter:
    """End-to-end: the installed command in its own process, on mutated captures."""
    tally: collections.Counter = collections.Counter()
    base = fd.capture_v1(n=6)
    paths = fd.all_paths(base)
    for k in range(count):
        value = rng.choice(fd.HOSTILE_SCALARS)
        doc = fd.Mutation(rng.choice(["replace", "delete", "nest", "stringify"]), rng.choice(paths), value).apply(base)
        path = fd.write_json(workdir / f"e2e-{k}.json", doc)
        t0 = time.monotonic()
        proc = subprocess.run([sys.executable, "-m", "app.cli", "solve", str(path)], capture_output=True, text=True,
                              timeout=120, cwd=ROOT)
        outcome = fd.Outcome(proc.returncode, proc.stdout, proc.stderr, 0.0)
        tally[proc.returncode] += 1
        fd.check_outcome(outcome, str(path))
        assert time.monotonic() - t0 < 60
    return tally


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--examples", type=int, default=2000, help="examples per target")
    parser.add_argument("--seed", type=int, default=None, help="Hypothesis seed (default: random)")
    parser.add_argument("--targets", default="capture-v1,capture-v2,capture-text,config,calibrate,solver",
                        help="comma-separated: capture-v1, capture-v2, capture-text, config, calibrate, solver")
    parser.add_argument("--subprocess", type=int, default=0, help="also this many end-to-end subprocess runs")
    args = parser.parse_args()
    run_seed = args.seed if args.seed is not None else random.randrange(2**32)
    print(f"fuzz: seed {run_seed}, {args.examples} examples per target", flush=True)
    failed = False
    with tempfile.TemporaryDirectory(prefix="tcpcal-fuzz-") as tmp:
        workdir = Path(tmp)
        for name in args.targets.split(","):
            tally: collections.Counter = collections.Counter()
            if name == "capture-v1":
                targets = [_capture_target(fd.capture_v1(n=6), workdir, tally),
                           _capture_target(fd.capture_v1(n=5, bursts=3), workdir, tally)]
            elif name == "capture-v2":
                targets = [_capture_target(fd.capture_v2(n=6), workdir, tally)]
            elif name == "capture-text":
                targets = [_capture_target(fd.capture_v1(n=6), workdir, tally, splice=True),
                           _capture_target(fd.capture_v2(n=6), workdir, tally, splice=True)]
            elif name == "config":
                targets = [_config_target(c, workdir, tally) for c in CONFIGS]
            elif name == "calibrate":
                targets = [_calibrate_target(workdir, tally)]
            elif name == "solver":
                targets = [_solver_target(tally)]
            else:
                parser.error(f"unknown target {name!r}")
            t0 = time.monotonic()
            try:
                for target in targets:
                    seed(run_seed)(_settings(args.examples)(target))()
                status = "ok"
            except Exception as exc:  # the report, with Hypothesis's falsifying example in its notes
                traceback.print_exception(exc, file=sys.stderr)
                status = f"FAILED: {type(exc).__name__}: {str(exc).splitlines()[0] if str(exc) else ''}"
                failed = True
            codes = ", ".join(f"exit {c}: {n}" for c, n in sorted(tally.items()))
            print(f"{name:13s} {status}  ({time.monotonic() - t0:.0f} s; {codes})", flush=True)
        if args.subprocess:
            t0 = time.monotonic()
            try:
                tally = _subprocess_runs(args.subprocess, workdir, random.Random(run_seed))
                status = "ok"
            except AssertionError as exc:
                status, tally, failed = f"FAILED: {exc}", collections.Counter(), True
            codes = ", ".join(f"exit {c}: {n}" for c, n in sorted(tally.items()))
            print(f"{'subprocess':13s} {status}  ({time.monotonic() - t0:.0f} s; {codes})", flush=True)
    return 1 if failed else 0


if __name__ == "__main__":
    sys.exit(main())

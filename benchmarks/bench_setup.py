"""Problem setup time of every registered problem at its default size, each in a fresh
process: first with an empty compilation cache (a first run after a fresh install), then
again with the cache that process filled (a rerun).

    python benchmarks/bench_setup.py [PROBLEM ...] [--repeat K]

For each problem it prints the setup's wall time and, of it, JAX's tracing, lowering, XLA
compilation and cache loads (`jspmhd._timing.phase_clock`, as in the table that
``jspmhd run`` ends with), the particle count, and the minimum over ``--repeat`` processes
of each kind. The issue's figure is the setup of each problem at most 1 s. The import of
JAX and jspmhd is not part of it (``jspmhd run`` reports it as its own phase).
"""

from __future__ import annotations

import argparse
import json
import os
import pathlib
import subprocess
import sys
import tempfile

ROOT = pathlib.Path(__file__).resolve().parents[1]

CHILD = """
import json, sys
import jax, jspmhd
from jspmhd._timing import phase_clock
spec = jspmhd.problems.get_problem(sys.argv[1])
with phase_clock() as t:
    particles, config = spec.setup()
    jax.block_until_ready(particles)
t["particles"] = int(particles.x.shape[0])
print("RESULT " + json.dumps(t))
"""


def setup_time(problem: str, cache_dir: str) -> dict:
    """One fresh process: the setup's phase totals (seconds) and particle count."""
    env = dict(os.environ, JSPMHD_CACHE_DIR=cache_dir)
    env["PYTHONPATH"] = os.pathsep.join(filter(None, [env.get("PYTHONPATH"), str(ROOT)]))
    # (run in the cache directory: `python -c` puts the working directory first on the
    # path, which would shadow a PYTHONPATH that names another checkout)
    proc = subprocess.run([sys.executable, "-c", CHILD, problem], capture_output=True,
                          text=True, env=env, cwd=cache_dir)
    for line in proc.stdout.splitlines():
        if line.startswith("RESULT "):
            return json.loads(line[len("RESULT "):])
    raise RuntimeError(f"{problem}: setup failed: {proc.stderr.strip()[-400:]}")


def main(argv=None) -> list[dict]:
    """Prints the table; returns one dict per problem: problem, first, again (the fastest
    process of each kind, as `setup_time` gives it)."""
    sys.path.insert(0, str(ROOT))
    from jspmhd.problems import PROBLEMS  # noqa: E402  (registry only: no backend started)

    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("problems", nargs="*", default=sorted(PROBLEMS))
    parser.add_argument("--repeat", type=int, default=1,
                        help="processes of each kind; the minimum is printed")
    args = parser.parse_args(argv)
    print(f"{'problem':<15}{'N':>8}  {'first (trace lower compile)':>34}  {'again (cache)':>18}")
    rows = []
    for problem in args.problems:
        first, again = [], []
        for _ in range(args.repeat):
            with tempfile.TemporaryDirectory() as cache:
                first.append(setup_time(problem, cache))
                again.append(setup_time(problem, cache))
        f = min(first, key=lambda t: t["wall"])
        a = min(again, key=lambda t: t["wall"])
        print(f"{problem:<15}{f['particles']:>8}  {f['wall']:6.2f} s ({f['trace']:.2f} "
              f"{f['lower']:.2f} {f['compile']:.2f}){'':>12}  {a['wall']:6.2f} s "
              f"({a['cache']:.2f})", flush=True)
        rows.append(dict(problem=problem, first=f, again=a))
    return rows


if __name__ == "__main__":
    main()

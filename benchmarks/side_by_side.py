"""jspmhd against ndspmhd, side by side on this machine: whole-process wall times.

    python benchmarks/side_by_side.py [orszag-tang blast-wave brio-wu] [--anchor PATH]
                                      [--once] [--jspmhd-only] [--t-end T] [--resolution N]
                                      [--timings] [--repeat K]

For each problem it runs ndspmhd (the seed authors' Fortran SPMHD code, through the anchor
script ``ndspmhd.sh orszag-tang|blast``, which builds it with gfortran and prints
``ndspmhd <problem> wall <s> steps <n> particles <N>`` as its last line), then
``jspmhd run PROBLEM --no-plot`` (its defaults: 10 snapshots; Brio-Wu with 100 outputs,
``--output-every 0.001``) as a fresh process, twice:
first with an empty compilation cache (a first run after a fresh install), then again with
the cache that run filled (a rerun). It prints both walls, the steps and the ratio jspmhd / ndspmhd.

The anchor is taken from ``--anchor``, else ``$NDSPMHD_ANCHOR``, else
``../shared/anchors/ndspmhd.sh`` beside the repository. Where it (or gfortran) is missing,
or for problems it does not have (brio-wu), the ndspmhd column says so and only jspmhd runs.
Wall times on a shared machine are noisy: compare ratios from one invocation. With
``--timings`` it also prints the time table each jspmhd run ends with (`jspmhd._timing`):
where a first run's seconds go (imports, setup, tracing, lowering, XLA compilation, the
steps).

The machine's speed can drift by 20-25% within minutes, and not alike for the two codes
(ndspmhd's Orszag-Tang took 36 s in one invocation and 45 s in another). With ``--repeat K``
each problem runs K rounds of (ndspmhd, jspmhd first run, jspmhd again), one after the
other, and a last line gives the median ratio of the rounds and their range: a ratio from
adjacent runs, not from runs minutes apart.
"""

from __future__ import annotations

import argparse
import os
import pathlib
import re
import shutil
import statistics
import subprocess
import sys
import tempfile
import time

ROOT = pathlib.Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from jspmhd._timing import parse_table  # noqa: E402  (no JAX backend is started by it)

# jspmhd problem -> the anchor's name for it
ANCHOR_NAMES = {"orszag-tang": "orszag-tang", "blast-wave": "blast"}
# the outputs a problem's figure is measured with (else the run's default, 10 snapshots):
# Brio-Wu's whole-process figure is for 100 outputs, one every 0.001 to t = 0.1
PROBLEM_ARGS = {"brio-wu": ["--output-every", "0.001"]}
DONE = re.compile(r"done: t = \S+, (\d+) steps in ([\d.]+) s \(compile ([\d.]+) s\)")


def find_anchor(explicit: str | None) -> pathlib.Path | None:
    for candidate in (explicit, os.environ.get("NDSPMHD_ANCHOR"),
                      ROOT.parent / "shared" / "anchors" / "ndspmhd.sh"):
        if candidate and pathlib.Path(candidate).is_file():
            return pathlib.Path(candidate)
    return None


def run_ndspmhd(anchor: pathlib.Path | None, problem: str) -> dict:
    if problem not in ANCHOR_NAMES:
        return {"skipped": "no ndspmhd setup for this problem"}
    if anchor is None:
        return {"skipped": "anchor script not found"}
    if shutil.which("gfortran") is None:
        return {"skipped": "gfortran not installed"}
    proc = subprocess.run(["bash", str(anchor), ANCHOR_NAMES[problem]], capture_output=True,
                          text=True)
    last = (proc.stdout.strip().splitlines() or [""])[-1]
    m = re.search(r"wall ([\d.]+) steps (\d+) particles (\d+)", last)
    if proc.returncode != 0 or m is None:
        return {"skipped": f"ndspmhd failed: {last[:120]}"}
    return {"wall": float(m.group(1)), "steps": int(m.group(2)), "particles": int(m.group(3))}


def run_jspmhd(problem: str, cache_dir: str, workdir: str, extra=()) -> dict:
    env = dict(os.environ, JSPMHD_CACHE_DIR=cache_dir)
    for name in ("JSPMHD_COMPILATION_CACHE", "JSPMHD_PROGRAM_CACHE"):  # a user's defaults
        env.pop(name, None)
    cmd = [sys.executable, "-m", "jspmhd.cli", "run", problem, "--no-plot",
           "--out", os.path.join(workdir, f"{problem}.h5"), *PROBLEM_ARGS.get(problem, []),
           *extra]
    start = time.perf_counter()
    proc = subprocess.run(cmd, capture_output=True, text=True, env=env, cwd=workdir)
    wall = time.perf_counter() - start
    m = DONE.search(proc.stderr + proc.stdout)
    if proc.returncode != 0 or m is None:
        tail = (proc.stderr.strip().splitlines() or ["?"])[-1]
        raise RuntimeError(f"jspmhd run {problem} failed: {tail}")
    lines = proc.stderr.splitlines()
    table = next((lines[i:] for i, line in enumerate(lines) if line.startswith("time (s)")), [])
    return {"wall": wall, "steps": int(m.group(1)), "compile": float(m.group(3)),
            "table": "\n".join(table), "timings": parse_table(proc.stderr)}


def _round(problem: str, anchor, args, extra) -> dict:
    """One round: ndspmhd, then jspmhd with an empty cache, then again; prints its line."""
    nd = ({"skipped": "not asked for"} if args.jspmhd_only
          else run_ndspmhd(anchor, problem))
    with tempfile.TemporaryDirectory() as cache, tempfile.TemporaryDirectory() as work:
        cold = run_jspmhd(problem, cache, work, extra)
        warm = None if args.once else run_jspmhd(problem, cache, work, extra)
    if "wall" in nd:
        ref = f"{nd['wall']:7.2f} s {nd['steps']:5d} st"
    else:
        ref = f"skipped ({nd['skipped']})"
    line = (f"{problem:<12} ndspmhd {ref} | jspmhd first run {cold['wall']:7.2f} s "
            f"{cold['steps']:5d} st (compile {cold['compile']:.1f} s)")
    if warm is not None:
        line += f" | again {warm['wall']:7.2f} s (compile {warm['compile']:.1f} s)"
    if "wall" in nd:
        line += f" | ratio {cold['wall'] / nd['wall']:.2f}"
        if warm is not None:
            line += f" / {warm['wall'] / nd['wall']:.2f}"
    print(line, flush=True)
    if args.timings:
        for label, r in (("first run", cold), ("again", warm)):
            if r is not None and r["table"]:
                print(f"  jspmhd {label}:\n    " + r["table"].replace("\n", "\n    "),
                      flush=True)
    return dict(problem=problem, ndspmhd=nd, cold=cold, warm=warm)


def _summary(problem: str, rounds: list[dict]) -> str:
    """The median (and range) over rounds of each wall and of the ratios jspmhd / ndspmhd
    of the same round."""
    def stat(values, fmt):
        return (f"{fmt.format(statistics.median(values))} [{fmt.format(min(values))}, "
                f"{fmt.format(max(values))}]")

    parts = [f"{problem:<12} median of {len(rounds)} rounds:"]
    walls = {"ndspmhd": [r["ndspmhd"]["wall"] for r in rounds if "wall" in r["ndspmhd"]],
             "first run": [r["cold"]["wall"] for r in rounds],
             "again": [r["warm"]["wall"] for r in rounds if r["warm"] is not None]}
    parts += [f"{k} {stat(v, '{:.2f}')} s" for k, v in walls.items() if v]
    for label, key in (("ratio first run", "cold"), ("ratio again", "warm")):
        ratios = [r[key]["wall"] / r["ndspmhd"]["wall"] for r in rounds
                  if "wall" in r["ndspmhd"] and r[key] is not None]
        if ratios:
            parts.append(f"{label} {stat(ratios, '{:.2f}')}")
    return " | ".join(parts)


def main(argv=None) -> list[dict]:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("problems", nargs="*", default=["orszag-tang", "blast-wave", "brio-wu"])
    ap.add_argument("--anchor", default=None, help="path of ndspmhd.sh")
    ap.add_argument("--once", action="store_true", help="only the first (cold-cache) run")
    ap.add_argument("--jspmhd-only", action="store_true", help="do not run ndspmhd")
    ap.add_argument("--t-end", default=None, help="jspmhd end time (toy runs)")
    ap.add_argument("--resolution", default=None, help="jspmhd resolution (toy runs)")
    ap.add_argument("--repeat", type=int, default=1, metavar="K",
                    help="rounds of (ndspmhd, jspmhd, jspmhd again) per problem, interleaved; "
                         "a last line gives the median ratios (default 1)")
    ap.add_argument("--timings", action="store_true",
                    help="also print each jspmhd run's time table (import, setup, run: "
                         "tracing, lowering, XLA compilation, cache loads, the rest)")
    args = ap.parse_args(argv)
    if args.repeat < 1:
        ap.error(f"--repeat: must be >= 1, got {args.repeat}")
    extra = [a for k, v in (("--t-end", args.t_end), ("--resolution", args.resolution))
             if v is not None for a in (k, str(v))]
    anchor = None if args.jspmhd_only else find_anchor(args.anchor)

    rows = []
    for problem in args.problems:
        rounds = [_round(problem, anchor, args, extra) for _ in range(args.repeat)]
        rows.append(dict(rounds[0], rounds=rounds))
        if args.repeat > 1:
            print(_summary(problem, rounds), flush=True)
    return rows


if __name__ == "__main__":
    main()

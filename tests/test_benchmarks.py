"""The benchmark scripts run end to end at toy sizes (their full sizes are for the notes)."""

from __future__ import annotations

import importlib.util
from pathlib import Path

BENCHMARKS = Path(__file__).resolve().parents[1] / "benchmarks"


def _load(name):
    spec = importlib.util.spec_from_file_location(f"_bench_{name}", BENCHMARKS / f"{name}.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def test_bench_tune_runs_at_toy_size(capsys):
    _load("bench_tune").main(["--resolution", "8", "--steps", "6", "--fast-compile"])
    out = capsys.readouterr().out
    assert "gradient (s)" in out and "no fix (eps = 0)" in out
    assert "nan" not in out.lower()


def test_side_by_side_runs_at_toy_size(capsys):
    rows = _load("side_by_side").main(["shock-tube", "--jspmhd-only", "--t-end", "0.002",
                                       "--timings"])
    out = capsys.readouterr().out
    (row,) = rows
    assert "skipped" in row["ndspmhd"] and "skipped" in out
    assert row["cold"]["steps"] > 0 and row["warm"]["steps"] == row["cold"]["steps"]
    # the rerun loads what the first run compiled
    assert row["warm"]["compile"] < row["cold"]["compile"]
    # the time tables: the first run traces and compiles its steps; the rerun does neither
    # (the program store and the compilation cache serve them; a few op-by-op conversions
    # outside the compiled steps still trace and load)
    assert out.count("time (s)") == 2 and "jspmhd first run:" in out
    cold, warm = row["cold"]["timings"]["run"], row["warm"]["timings"]["run"]
    assert cold["trace"] > 0.1 and cold["compile"] > 0.5
    assert warm["trace"] < 0.2 * cold["trace"] and warm["compile"] < 0.1 * cold["compile"]
    assert warm["cache"] > 0
    for table in (row["cold"]["timings"], row["warm"]["timings"]):
        assert set(table) == {"import", "setup", "run", "total"}
        for phase in ("setup", "run"):  # the columns add up to the wall time (2-digit text)
            t = table[phase]
            parts = t["trace"] + t["lower"] + t["compile"] + t["cache"] + t["other"]
            assert abs(parts - t["wall"]) <= 0.03, table


def test_bench_setup_runs_at_toy_size(capsys):
    (row,) = _load("bench_setup").main(["shock-tube"])
    assert "shock-tube" in capsys.readouterr().out
    first, again = row["first"], row["again"]
    assert first["particles"] == again["particles"] > 0
    # the first process compiles the setup's programs, the second loads them
    assert first["compile"] > 0.05 and again["compile"] < 0.2 * first["compile"]
    assert again["cache"] > 0


def test_side_by_side_summary_is_the_median_of_same_round_ratios():
    """``--repeat``'s last line: each ratio is taken within its round (jspmhd over the
    ndspmhd run beside it), then the median and range over rounds; a round whose ndspmhd
    was skipped gives walls but no ratio."""
    side = _load("side_by_side")

    def round_(nd, cold, warm):
        return {"ndspmhd": {"wall": nd} if nd else {"skipped": "x"},
                "cold": {"wall": cold}, "warm": None if warm is None else {"wall": warm}}

    # ratios of the rounds: first 2.0, 1.0, 1.5 (median 1.5); again 0.5, 0.25, 0.75
    line = side._summary("blast", [round_(10.0, 20.0, 5.0), round_(20.0, 20.0, 5.0),
                                   round_(12.0, 18.0, 9.0)])
    assert "median of 3 rounds" in line
    assert "ndspmhd 12.00 [10.00, 20.00] s" in line
    assert "first run 20.00 [18.00, 20.00] s" in line
    assert "ratio first run 1.50 [1.00, 2.00]" in line
    assert "ratio again 0.50 [0.25, 0.75]" in line
    # the median of a pair is their mean; without ndspmhd there are no ratios
    line = side._summary("bw", [round_(None, 3.0, 1.0), round_(None, 5.0, 2.0)])
    assert "first run 4.00 [3.00, 5.00] s" in line and "again 1.50 [1.00, 2.00] s" in line
    assert "ratio" not in line and "ndspmhd" not in line
    # --once: no reruns, so no rerun ratio
    line = side._summary("ot", [round_(10.0, 9.0, None), round_(10.0, 11.0, None)])
    assert "ratio first run 1.00 [0.90, 1.10]" in line and "again" not in line


def test_bench_devices_runs_at_toy_size(capsys):
    bench = _load("bench_devices")
    rows = bench.main(["--cases", "2d:12", "--dtypes", "float64", "--repeats", "1"])
    rows += bench.main(["--cases", "3d:6", "--dtypes", "float32", "--repeats", "1"])
    out = capsys.readouterr().out
    assert out.startswith("device: cpu")
    assert len(rows) == 2 and all("error" not in r for r in rows), rows
    assert [(r["n"], r["dtype"]) for r in rows] == [(144, "float64"), (216, "float32")]
    assert all(r["rhs_ms"] > 0 and r["particle_steps_per_s"] > 0 for r in rows)


def test_bench_resistivity_runs_at_toy_size(capsys):
    rows = _load("bench_resistivity").main(["--problems", "ryu-jones-2a", "--choices",
                                             "fixed-velocity", "--factor", "0.1",
                                             "--t-end", "0.02"])
    out = capsys.readouterr().out
    (row,) = rows
    assert "best per component, ryu-jones-2a: rho fixed-velocity" in out
    assert all(0.0 < row[f] < 1.0 for f in ("rho", "vz", "Bz"))


def test_profile_step_runs_at_toy_size(capsys):
    rows = _load("profile_step").main(["--resolution", "12", "--steps", "2", "--top", "5"])
    out = capsys.readouterr().out
    assert "ms (median wall" in out
    assert 0 < len(rows) <= 5 and all(r["ms_per_step"] > 0 for r in rows)
    # sorted by time, each with its calls per step and HLO output shape
    assert [r["ms_per_step"] for r in rows] == sorted((r["ms_per_step"] for r in rows),
                                                      reverse=True)
    assert all(r["calls_per_step"] >= 1 and "[" in r["shape"] for r in rows)


def test_bench_compile_runs_at_toy_size(capsys):
    """The compile benchmark on a shock tube: the chunk compiled and run, and the stages."""
    out = _load("bench_compile").main(["shock-tube", "--repeat", "1", "--levels", "0",
                                       "--stages"])
    assert out["fusions"] > 0 and out["instructions"] > out["fusions"]
    (seconds,) = out["compile_s (level 0)"]
    assert seconds > 0 and out["chunk_s (level 0)"] > 0
    assert out["chunk_steps"] > 1  # the initial evaluation and steps to the first output
    stages = out["stages_compile_s"]
    assert list(stages) == ["build", "build+density+eos", "+gradient pass",
                            "+force pass (RHS)"]
    assert all(seconds > 0 for seconds in stages.values())
    assert "stages_compile_s" in capsys.readouterr().out


def test_profile_step_takes_a_registered_problem(capsys):
    rows = _load("profile_step").main(["--problem", "shock-tube", "--steps", "2", "--top", "3"])
    out = capsys.readouterr().out
    assert "shock-tube initial state" in out and "239 particles" in out
    assert 0 < len(rows) <= 3 and all(r["ms_per_step"] > 0 for r in rows)

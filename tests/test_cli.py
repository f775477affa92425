"""The ``jspmhd`` command line."""

from __future__ import annotations

import subprocess
import sys

import numpy as np
import pytest

from jspmhd import io
from jspmhd._timing import parse_table
from jspmhd.cli import main


def _fails(capsys, argv, *words):
    with pytest.raises(SystemExit) as exc:
        main(argv)
    assert exc.value.code == 2
    err = capsys.readouterr().err
    lines = err.strip().splitlines()
    assert len(lines) == 1, err
    assert lines[0].startswith("jspmhd: error: "), err
    assert "Traceback" not in err
    for word in words:
        assert word in lines[0], (word, lines[0])
    return lines[0]


def test_list_names_problems(capsys):
    assert main(["list"]) == 0
    out = capsys.readouterr().out
    assert "orszag-tang" in out
    assert "resolution=128" in out


@pytest.mark.parametrize(
    "argv, words",
    [
        (["run", "no-such-problem"], ["PROBLEM", "no-such-problem", "orszag-tang"]),
        (["run", "orszag-tang", "--resolution", "-4"], ["--resolution", "positive"]),
        (["run", "orszag-tang", "--resolution", "7.5"], ["--resolution", "integer"]),
        (["run", "orszag-tang", "--set", "bogus=1"], ["--set", "bogus", "allowed"]),
        (["run", "orszag-tang", "--set", "courant=2"], ["--set", "courant", "(0, 1]"]),
        (["run", "orszag-tang", "--set", "courant"], ["--set", "key=value"]),
        (["run", "orszag-tang", "--dtype", "float16"], ["--dtype", "float32", "float64"]),
        (["run", "orszag-tang", "--t-end", "-1"], ["--t-end"]),
        (["run", "orszag-tang", "--resolution", "abc"], ["--resolution"]),
        (["run"], ["PROBLEM"]),
        (["frobnicate"], ["frobnicate"]),
        ([], ["command"]),
        (["info", "/no/such/file.h5"], ["/no/such/file.h5"]),
        (["plot", "/no/such/file.h5"], ["/no/such/file.h5"]),
    ],
)
def test_bad_arguments_exit_2_with_one_line(capsys, argv, words):
    _fails(capsys, argv, *words)


@pytest.mark.parametrize("argv", [["run", "shock-tube", "--output", "x.h5"],
                                  ["run", "shock-tube", "--out", "x.h5"],
                                  ["plot", "run.h5", "--output", "x.h5"]])
def test_output_names_the_file(argv):
    """``--output`` is ``--out``, not an abbreviation of ``--output-every`` (which made
    ``--output x.h5`` fail with a float conversion error)."""
    from jspmhd.cli import _build_parser

    assert _build_parser().parse_args(argv).out == "x.h5"


def test_unreadable_file(capsys, tmp_path):
    bad = tmp_path / "bad.h5"
    bad.write_text("garbage")
    _fails(capsys, ["info", str(bad)], "bad.h5", "HDF5")


def test_module_entry_point_error():
    proc = subprocess.run([sys.executable, "-m", "jspmhd", "run", "nope"],
                          capture_output=True, text=True, timeout=120)
    assert proc.returncode == 2
    assert proc.stderr.strip().splitlines() == [proc.stderr.strip()]
    assert proc.stderr.startswith("jspmhd: error: ")


def test_run_info_plot_restart(capsys, tmp_path):
    out = tmp_path / "ot.h5"
    argv = ["run", "orszag-tang", "--resolution", "8", "--t-end", "0.02",
            "--output-every", "0.01", "--out", str(out), "--set", "courant=0.25"]
    assert main(argv) == 0
    captured = capsys.readouterr()
    assert str(out) in captured.out
    # the closing time table: one row per phase, the columns adding up to the wall time
    table = parse_table(captured.err)  # (in process: no import row; the CLI process has one)
    assert set(table) == {"setup", "run", "plot", "total"}
    for phase in ("setup", "run", "plot"):
        t = table[phase]
        parts = t["trace"] + t["lower"] + t["compile"] + t["cache"] + t["other"]
        assert abs(parts - t["wall"]) <= 0.03, table
    assert table["total"]["wall"] >= table["run"]["wall"] + table["setup"]["wall"]
    png = tmp_path / "ot.png"
    assert png.exists() and str(png) in captured.out
    data = io.read(out)
    np.testing.assert_allclose(data.times, [0.0, 0.01, 0.02])
    assert data.attrs["problem"] == "orszag-tang"
    assert data.attrs["config"]["courant"] == 0.25
    assert data.attrs["problem_parameters"]["resolution"] == 8

    assert main(["info", str(out)]) == 0
    info = capsys.readouterr().out
    assert "orszag-tang" in info and "snapshots:   3" in info
    assert "kinetic" in info and "magnetic" in info
    assert "cleaning (hyperbolic): energy" in info  # on in orszag-tang's defaults

    png2 = tmp_path / "p.png"
    assert main(["plot", str(out), "--snapshot", "1", "--field", "P", "--out",
                 str(png2)]) == 0
    assert png2.exists()
    _fails(capsys, ["plot", str(out), "--field", "temperature"], "--field", "rho")
    _fails(capsys, ["plot", str(out), "--snapshot", "9"], "--snapshot", "out of range")

    # continue to a later end time on the same output grid
    assert main(["run", "--restart", str(out), "--t-end", "0.03", "--no-plot"]) == 0
    assert "restarting" in capsys.readouterr().err
    data = io.read(out)
    np.testing.assert_allclose(data.times, [0.0, 0.01, 0.02, 0.03])
    steps = data.diagnostics["step"]
    np.testing.assert_array_equal(steps, np.arange(len(steps)))
    _fails(capsys, ["run", "--restart", str(out), "--set", "courant=0.1"], "--restart")


def test_info_reports_the_cleaning_energy(capsys, tmp_path):
    out = tmp_path / "otc.h5"
    assert main(["run", "orszag-tang", "--resolution", "8", "--t-end", "0.01", "--no-plot",
                 "--out", str(out), "--set", "cleaning=hyperbolic"]) == 0
    capsys.readouterr()
    assert main(["info", str(out)]) == 0
    line = [s for s in capsys.readouterr().out.splitlines() if "cleaning (hyperbolic)" in s]
    assert len(line) == 1 and "included in the total" in line[0]
    last = float(line[0].split("->")[1].split(",")[0])
    stored = io.read(out).diagnostics["cleaning_energy"][-1]
    assert last > 0 and last == float(f"{stored:.3g}")

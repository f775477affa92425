"""The public API's shape: lazy submodules, the deprecated module path, the version."""

from __future__ import annotations

import subprocess
import sys

import pytest

import jspmhd
from jspmhd.cli import main


def _python(code: str) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-W", "always::DeprecationWarning", "-c", code],
                          capture_output=True, text=True, timeout=300)


def test_submodules_are_attributes_after_a_bare_import():
    proc = _python(
        "import sys, jspmhd\n"
        "assert 'jspmhd.tune' not in sys.modules  # lazy: nothing imported up front\n"
        "print(callable(jspmhd.lagrangian.accelerations))\n"
        "print(jspmhd.tune.__name__, jspmhd.io.__name__, jspmhd.simulation.run.__name__)\n"
        "print(sorted(set(jspmhd.__all__) - set(dir(jspmhd))))\n")
    assert proc.returncode == 0, proc.stderr
    lines = proc.stdout.strip().splitlines()
    assert lines[0] == "True"
    assert lines[1] == "jspmhd.tune jspmhd.io run"
    assert lines[2] == "[]"  # every public name is listed by dir()
    with pytest.raises(AttributeError, match="no attribute 'nonsense'"):
        jspmhd.nonsense  # noqa: B018


def test_old_module_path_warns_and_the_function_still_runs():
    proc = _python(
        "import jspmhd\n"
        "from jspmhd.simulate import run, output_grid\n"
        "import jspmhd.simulate as m\n"
        "from jspmhd.simulation import run as new_run\n"
        "assert run is new_run and m.output_grid is output_grid\n"
        "p, c = jspmhd.problems.shock_tube(resolution=60)\n"
        "r = jspmhd.simulate(p, c, 0.002)\n"
        "print(float(r.t))\n")
    assert proc.returncode == 0, proc.stderr
    assert "jspmhd.simulate is deprecated" in proc.stderr
    assert "import from jspmhd.simulation" in proc.stderr
    assert float(proc.stdout.strip().splitlines()[-1]) == 0.002


def test_version(capsys):
    with pytest.raises(SystemExit) as exc:
        main(["--version"])
    assert exc.value.code == 0
    assert capsys.readouterr().out.strip() == f"jspmhd {jspmhd.__version__}"

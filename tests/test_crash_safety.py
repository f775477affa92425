"""Crash-safe output: runs killed with SIGKILL at random moments, a full disk, bad files.

A killed run must leave output that opens (`jspmhd info`), holds every snapshot whose
progress line was printed, and continues with ``--restart`` to the same bits as a run that
was never interrupted.
"""

from __future__ import annotations

import errno
import os
import re
import signal
import subprocess
import sys
import time
from pathlib import Path

import h5py
import numpy as np
import pytest
from test_io import EVERY, T_END, wave1d

from jspmhd import io
from jspmhd.cli import main
from jspmhd.simulation import resume, run

# a small Brio-Wu run with many snapshots: most of its wall time is spent between writes,
# but a kill lands inside a write often enough (100 parts and a consolidation)
T_RUN, EVERY_RUN = 0.06, 0.0005
RUN = ["run", "brio-wu", "--resolution", "250", "--t-end", str(T_RUN), "--output-every",
       str(EVERY_RUN), "--no-plot"]
_FIELDS = ("x", "v", "Brho", "energy", "h", "rho", "alpha", "alpha_B", "alpha_u")


def _cli(args, stderr, timeout=600):
    env = dict(os.environ, PYTHONUNBUFFERED="0")
    return subprocess.Popen([sys.executable, "-m", "jspmhd", *args], stdout=subprocess.DEVNULL,
                            stderr=stderr, env=env)


@pytest.fixture(scope="module")
def uninterrupted(tmp_path_factory):
    """The reference run (a fresh process, as the killed ones) and its wall time."""
    path = tmp_path_factory.mktemp("crash") / "ref.h5"
    log = path.with_suffix(".log")
    start = time.perf_counter()
    first = None
    with open(log, "w") as err:
        proc = _cli([*RUN, "--out", str(path)], err)
        while proc.poll() is None:  # when the first progress line appears
            if first is None and "snapshot 1:" in log.read_text():
                first = time.perf_counter() - start
            time.sleep(0.02)
    assert proc.returncode == 0
    wall = time.perf_counter() - start
    return path, wall, first if first is not None else 0.5 * wall


def _printed(log: Path) -> int:
    """The highest snapshot index whose progress line was printed (-1: none)."""
    found = re.findall(r"^snapshot (\d+):", log.read_text(), flags=re.M)
    return max(map(int, found)) if found else -1


def _kill_and_check(path: Path, when, reference: Path, restart: bool) -> str:
    """Start a run and SIGKILL it ``when``: ("after", seconds) from the start, or ("line", k,
    seconds) that long after the progress line of snapshot k appeared in its log."""
    log = path.with_suffix(".log")
    killed = False
    with open(log, "w") as err:
        proc = _cli([*RUN, "--out", str(path)], err)
        start = time.perf_counter()
        if when[0] == "after":
            deadline = start + when[1]
        else:
            deadline = None
            while proc.poll() is None and time.perf_counter() - start < 600:
                if f"snapshot {when[1]}:" in log.read_text():
                    deadline = time.perf_counter() + when[2]
                    break
                time.sleep(0.002)
        try:
            proc.wait(timeout=max(0.0, (deadline or 0.0) - time.perf_counter()))
        except subprocess.TimeoutExpired:
            os.kill(proc.pid, signal.SIGKILL)
            proc.wait()
            killed = True
    printed = _printed(log)
    if not (path.exists() or io.journal_path(path).exists()):
        assert printed < 0, f"snapshot {printed} was printed, but nothing is on disk"
        return "nothing written yet"
    try:
        data = io.read(path, snapshots=False)
    except ValueError:
        # killed before the first snapshot's header was in place: only an empty journal
        assert printed < 0
        return "empty journal"
    assert len(data.snapshots) >= printed + 1, (len(data.snapshots), printed)
    assert main(["info", str(path)]) == 0
    if not data.snapshots:  # killed between the journal's header and snapshot 0
        return "no snapshot yet"
    assert data.diagnostics["step"][-1] == data.snapshots[-1]["step"]
    if restart:
        if data.unfinished:
            with open(path.with_suffix(".restart.log"), "w") as err:
                assert _cli(["run", "--restart", str(path), "--no-plot"], err).wait(600) == 0
        assert not io.journal_path(path).exists()
        done, ref = io.read(path), io.read(reference)
        np.testing.assert_array_equal(done.times, ref.times)
        for name in _FIELDS:
            np.testing.assert_array_equal(done.snapshots[-1][name], ref.snapshots[-1][name])
        np.testing.assert_array_equal(done.diagnostics["total_energy"],
                                      ref.diagnostics["total_energy"])
    return (f"{'killed' if killed else 'finished'}: {len(data.snapshots)} snapshots"
            f"{' (unfinished)' if data.unfinished else ''}, {printed + 1} printed")


def _kills(tmp_path, uninterrupted, n_kills, n_restarts, seed):
    reference, wall, first = uninterrupted
    rng = np.random.default_rng(seed)
    n_lines = int(round(T_RUN / EVERY_RUN))
    # one moment in the start-up; the others a random time (up to 50 ms, inside a part's
    # write often enough) after the progress line of a random snapshot, the last one
    # included (then the kill may land in the consolidation)
    moments = [("after", float(rng.uniform(0.3, first)))]
    for k in rng.integers(1, n_lines + 1, size=n_kills - 1):
        moments.append(("line", int(k), float(rng.uniform(0.0, 0.05))))
    if n_kills > 2:
        moments[-1] = ("line", n_lines, float(rng.uniform(0.0, 0.3)))
    restart_at = set(1 + rng.choice(n_kills - 1, size=min(n_restarts, n_kills - 1),
                                    replace=False))
    outcomes = [_kill_and_check(tmp_path / f"k{i}.h5", when, reference, i in restart_at)
                for i, when in enumerate(moments)]
    print(f"kills at {moments} (run {wall:.1f} s, first snapshot line at {first:.1f} s): "
          f"{outcomes}")
    # the kills after a progress line found that snapshot (at least) on disk, i.e. the lines
    # reach the log as they are printed and only once their snapshot is written
    killed = [o for o, w in zip(outcomes, moments) if w[0] == "line" and o.startswith("killed")]
    assert killed, outcomes


def test_killed_runs_stay_readable_and_resume_bitwise(tmp_path, uninterrupted):
    _kills(tmp_path, uninterrupted, n_kills=3, n_restarts=1, seed=1)


@pytest.mark.slow
def test_killed_runs_stay_readable_and_resume_bitwise_20(tmp_path, uninterrupted):
    _kills(tmp_path, uninterrupted, n_kills=24, n_restarts=24, seed=2)


# ------------------------------------------------------------------------------------------
# the journal, in process


@pytest.fixture(scope="module")
def state():
    return wave1d()


def _same_run(a: Path, b: Path) -> None:
    da, db = io.read(a), io.read(b)
    np.testing.assert_array_equal(da.times, db.times)
    for sa, sb in zip(da.snapshots, db.snapshots):
        for name in _FIELDS:
            np.testing.assert_array_equal(sa[name], sb[name])
    assert set(da.diagnostics) == set(db.diagnostics)
    for key in da.diagnostics:
        np.testing.assert_array_equal(da.diagnostics[key], db.diagnostics[key])


def _stop_at(index):
    def callback(i, particles, t):
        if i == index:
            raise SystemExit  # after snapshot ``index`` was written
    return callback


def test_journal_reads_as_the_file_and_restarts_from_it(state, tmp_path, monkeypatch, capsys):
    p, cfg = state
    ref = tmp_path / "ref.h5"
    run(p, cfg, T_END, output_every=EVERY, out=ref, log=None, steps_per_chunk=4)
    assert ref.exists() and not io.journal_path(ref).exists()
    close = io.Writer.close
    # a run killed after snapshot 2 is on disk (no consolidation: what SIGKILL leaves)
    monkeypatch.setattr(io.Writer, "close", io.Writer.wait)
    killed = tmp_path / "killed.h5"
    with pytest.raises(SystemExit):
        run(p, cfg, T_END, output_every=EVERY, out=killed, log=None, steps_per_chunk=4,
            callback=_stop_at(2))
    journal = io.journal_path(killed)
    assert journal.is_dir() and not killed.exists()
    data = io.read(killed)
    assert data.unfinished and len(data.snapshots) == 3
    capsys.readouterr()
    assert main(["info", str(killed)]) == 0
    assert "status:      unfinished" in capsys.readouterr().out
    assert data.diagnostics["step"][-1] == data.snapshots[-1]["step"]
    # resume in place from snapshot 1 (part 2 dropped): bitwise the uninterrupted run
    monkeypatch.setattr(io.Writer, "close", close)
    resume(killed, index=1, log=None, steps_per_chunk=4)
    assert killed.exists() and not journal.exists()
    _same_run(killed, ref)
    # a restart killed in its turn: base (the file, 2 of its 4 snapshots in use) + parts
    io.truncate_copy(ref, ref, 1)
    assert io.read(ref).unfinished and len(io.read(ref).snapshots) == 2
    monkeypatch.setattr(io.Writer, "close", io.Writer.wait)
    with pytest.raises(SystemExit):
        resume(ref, log=None, steps_per_chunk=4, callback=_stop_at(3))
    monkeypatch.setattr(io.Writer, "close", close)
    assert len(io.read(ref).snapshots) == 4 and io.read(ref).unfinished
    _same_run(ref, killed)
    # resume from it into another file, then consolidate it where it is
    other = tmp_path / "other.h5"
    resume(ref, index=2, out=other, log=None, steps_per_chunk=4)
    _same_run(other, killed)
    assert io.consolidate(ref) and not io.consolidate(ref)
    assert not io.read(ref).unfinished
    _same_run(ref, killed)


def test_already_finished_journal_is_consolidated_by_resume(state, tmp_path):
    p, cfg = state
    path = tmp_path / "done.h5"
    run(p, cfg, T_END, output_every=EVERY, out=path, log=None, steps_per_chunk=4)
    io.truncate_copy(path, path, -1)  # the journal of a run killed while consolidating
    messages = []
    resume(path, log=messages.append)
    assert path.exists() and not io.journal_path(path).exists()
    assert "reached" in messages[0]
    assert len(io.read(path).snapshots) == 4


def test_full_disk_stops_with_one_line_and_keeps_what_was_written(state, tmp_path, monkeypatch,
                                                                  capsys):
    p, cfg = state
    path = tmp_path / "full.h5"
    calls = {"n": 0}
    real = io._write_part

    def write_part(target, fill, fsync):
        calls["n"] += 1
        if calls["n"] == 3:
            raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))
        real(target, fill, fsync)

    monkeypatch.setattr(io, "_write_part", write_part)
    with pytest.raises(OSError, match=r"could not write snapshot 2 .*No space left.*holds "
                                      r"snapshots 0-1"):
        run(p, cfg, T_END, output_every=EVERY, out=path, log=None, steps_per_chunk=4)
    data = io.read(path)
    assert len(data.snapshots) == 2 and not data.unfinished
    # the disk is still full when the run file is written: the journal stays, readable
    path2 = tmp_path / "full2.h5"
    calls["n"] = 0
    real_atomic = io._atomic_h5

    def atomic(target, fill, fsync):
        if Path(target).name == path2.name:
            raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))
        real_atomic(target, fill, fsync)

    monkeypatch.setattr(io, "_atomic_h5", atomic)
    with pytest.raises(OSError, match="could not write snapshot 2"):
        run(p, cfg, T_END, output_every=EVERY, out=path2, log=None, steps_per_chunk=4)
    data = io.read(path2)
    assert data.unfinished and len(data.snapshots) == 2
    # through the CLI: one line, no traceback
    monkeypatch.setattr(io, "_write_part", real)
    monkeypatch.setattr(io, "_atomic_h5", real_atomic)
    calls["n"] = 0
    monkeypatch.setattr(io, "_write_part", write_part)
    with pytest.raises(SystemExit) as exc:
        main(["run", "brio-wu", "--resolution", "150", "--t-end", "0.002", "--output-every",
              "0.0005", "--no-plot", "--out", str(tmp_path / "cli.h5")])
    assert exc.value.code != 0
    err = capsys.readouterr().err.strip().splitlines()
    assert err[-1].startswith("jspmhd: error: ") and "No space left" in err[-1], err
    assert "Traceback" not in "\n".join(err)
    assert len(io.read(tmp_path / "cli.h5").snapshots) == 2


def _one_line_error(capsys, argv, *words):
    with pytest.raises(SystemExit) as exc:
        main(argv)
    assert exc.value.code == 2
    lines = capsys.readouterr().err.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("jspmhd: error: "), lines
    for word in words:
        assert word in lines[0], (word, lines[0])


def test_truncated_foreign_and_newer_files_are_refused(state, tmp_path, capsys):
    p, cfg = state
    good = tmp_path / "good.h5"
    run(p, cfg, 0.01, out=good, log=None, steps_per_chunk=4)
    truncated = tmp_path / "truncated.h5"
    truncated.write_bytes(good.read_bytes()[: good.stat().st_size // 2])
    foreign = tmp_path / "foreign.h5"
    with h5py.File(foreign, "w") as f:
        f["x"] = np.arange(3)
    newer = tmp_path / "newer.h5"
    newer.write_bytes(good.read_bytes())
    with h5py.File(newer, "a") as f:
        f.attrs["schema_version"] = io.SCHEMA_VERSION + 1
    for command in ("info", "restart"):
        argv = (lambda f: ["info", str(f)]) if command == "info" else \
            (lambda f: ["run", "--restart", str(f), "--no-plot"])
        _one_line_error(capsys, argv(truncated), "truncated.h5", "not a readable HDF5")
        _one_line_error(capsys, argv(foreign), "foreign.h5", "not a jspmhd run file")
        _one_line_error(capsys, argv(newer), "newer.h5", "schema", "upgrade")
    assert main(["info", str(good)]) == 0

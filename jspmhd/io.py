"""HDF5 output of runs (h5py): one file per run, written crash-safely through a journal.

Layout of a run file::

    /                      attrs: jspmhd_version, schema_version, problem, ndim, n_particles,
                                  dtype, energy_variable, config (JSON), t_end, integrator,
                                  output_every, output_times, problem_parameters, ...
    /snapshots/000000      attrs: time, step, neighbours (JSON capacity)
        x (N, ndim), v (N, 3), B (N, 3), m, rho, u, P, h, divB (N,)
        Brho (N, 3), energy, alpha, alpha_B, alpha_u, psi (N,), fixed (N,) bool   (restart)
        rates/ dvdt (N, 3), dBrhodt (N, 3), denergydt, dalphadt, dalphaBdt, dalphaudt,
               dlnrhodt, dpsidt (N,), dt ()               (the carried derivative: restart)
    (psi = the cleaning field psi/c_h, dpsidt and dlnrhodt are absent from files written
    before divergence cleaning and the h prediction existed; readers take them as zeros)
    /diagnostics           one resizable dataset per time series (time, step, dt, dt_max,
                           energies, momentum (n, 3), ...)

The root ``config`` attribute is ``Config.parameters()`` plus ``box`` ({lower, upper,
periodic}) and ``neighbours`` (the capacity at the start; every snapshot stores the one in
use). JSON-valued attributes (dicts, lists, None) are stored as JSON strings and decoded by
`read`.

Crash safety: while a run writes ``run.h5`` it keeps a journal directory ``run.h5.parts``:
``header.h5`` (the root attributes), an optional ``base.h5`` (a run file whose first
``base_snapshots`` snapshots are in use, after a restart) and one part per snapshot
(``000012.h5``: the snapshot group and the diagnostics rows since the previous one). Every
file there is written under a temporary name, synced and renamed, so a process killed at
any moment (SIGKILL, out of memory, a batch system's limit, a power cut) leaves only whole
files. The writer also copies each part, once written, into the run file it builds in the
journal (``run.building.h5``, which readers ignore); `Writer.close` adds the diagnostics rows,
syncs it and renames it to ``run.h5`` (atomically), then removes the journal; where that
building failed (or after a kill) the run file is written from the parts instead
(`consolidate`). `read` and the other readers read a journal, when there is one, as if it were
the file; `jspmhd.resume` continues it.
"""

from __future__ import annotations

import contextlib
import dataclasses
import json
import os
import shutil
from pathlib import Path
from typing import Any

import h5py
import jax.numpy as jnp
import numpy as np

from ._config import Config
from ._state import Box, Particles, astype
from .equations import internal_energy_on_host

__all__ = [
    "RunData",
    "SnapshotWriteError",
    "Writer",
    "config_from_dict",
    "config_to_dict",
    "load_particles",
    "load_restart",
    "read",
    "read_snapshot",
    "truncate_copy",
]

# 1: the single-file layout without a schema_version attribute; 2: the same layout, written
# through the journal (readers of 2 read 1)
SCHEMA_VERSION = 2

_RATES = ("dvdt", "dBrhodt", "denergydt", "dalphadt", "dalphaBdt", "dalphaudt", "dlnrhodt",
          "dpsidt")
_STATE = ("x", "v", "m", "Brho", "energy", "h", "rho", "alpha", "alpha_B", "alpha_u", "psi",
          "fixed")
# added later (divergence cleaning, the h prediction): zeros when a file lacks them
_OPTIONAL = ("psi", "dpsidt", "dlnrhodt")


def _capacity_to_dict(cap) -> dict | None:
    if cap is None:
        return None
    out = {}
    for f in dataclasses.fields(cap):
        value = getattr(cap, f.name)
        out[f.name] = list(value) if isinstance(value, tuple) else value
    return out


def _capacity_from_dict(d):
    if d is None:
        return None
    from .neighbours import NeighbourCapacity

    return NeighbourCapacity(**d)


def config_to_dict(config: Config) -> dict[str, Any]:
    """JSON-serialisable description of a config: ``parameters()`` + box + neighbours."""
    d = dict(config.parameters())
    d["box"] = dict(lower=np.asarray(config.box.lower, dtype=float).tolist(),
                    upper=np.asarray(config.box.upper, dtype=float).tolist(),
                    periodic=list(config.box.periodic))
    d["neighbours"] = _capacity_to_dict(config.neighbours)
    return d


def config_from_dict(d: dict[str, Any], *, dtype=None) -> Config:
    """Rebuild a `Config` from `config_to_dict`'s output (ValueError if it cannot be).

    Args:
        d: the dict; dtype: optional float dtype of the leaves (e.g. ``jnp.float32``).
    """
    d = dict(d)
    box = d.pop("box")
    capacity = _capacity_from_dict(d.pop("neighbours", None))
    config = Config(box=Box(box["lower"], box["upper"], periodic=tuple(box["periodic"])))
    config = config.replace(**d)
    if capacity is not None:
        config = config.replace(neighbours=capacity)
    if dtype is not None:
        config = astype(config, dtype)
    return config


def _encode(value):
    if isinstance(value, dict | list | tuple) or value is None:
        return json.dumps(value)
    if isinstance(value, np.generic):
        return value.item()
    return value


def _decode(value):
    if isinstance(value, bytes):
        value = value.decode()
    if isinstance(value, str) and (value[:1] in "{[" or value == "null"):
        try:
            return json.loads(value)
        except ValueError:
            return value
    if isinstance(value, np.generic):
        return value.item()
    return value


def _version() -> str:
    from . import __version__

    return __version__


class SnapshotWriteError(OSError):
    """A snapshot part could not be written (e.g. a full disk); the message says what the
    output still holds. Attribute ``index``: the snapshot that failed."""

    def __init__(self, message: str, index: int):
        super().__init__(message)
        self.index = index


class Writer:
    """Writes one run's output crash-safely (see the module doc): a journal directory while
    the run goes on, consolidated into the single run file by `close`.

    Every snapshot is one part file, written to a temporary name, synced and renamed, so that
    a killed process leaves only whole parts; `read` and friends read the journal of an
    unfinished run as if it were the file.

    Args:
        path: the run file (created or replaced at `close`; until then ``path + ".parts"``).
        config: the run's `Config` (stored in the root ``config`` attribute).
        problem: problem name (root attribute).
        attrs: extra root attributes (JSON-encoded if dicts, lists or None).
        append: continue the journal that `truncate_copy` prepared (restart): its root
            attributes are kept, except those given in ``attrs``.
        fsync: sync every part to disk before it counts (a power cut loses nothing written).
        background: write the parts in a background thread, in order, so that the next
            steps compute meanwhile (``write_snapshot`` copies the arrays to the host first;
            ``on_written`` callbacks say when a part is on disk). A failed write is raised
            by the next call (``write_snapshot``, `wait`, `close`) as `SnapshotWriteError`.
    """

    def __init__(self, path, *, config: Config, problem: str | None = None,
                 attrs: dict | None = None, append: bool = False, fsync: bool = True,
                 background: bool = True):
        self.path = str(path)
        self.journal = journal_path(path)
        self.fsync = fsync
        self.closed = False
        self._pool = None
        if background:
            from concurrent.futures import ThreadPoolExecutor

            self._pool = ThreadPoolExecutor(max_workers=1, thread_name_prefix="jspmhd-io")
        self._pending: list = []
        # the diagnostics rows of every snapshot the journal holds, in order (the journal's
        # earlier ones, read once, then one dict per written snapshot), so that `close` need
        # not read them back from each part (for the 101 parts of a Brio-Wu run that was half
        # of the consolidation)
        self._rows: list[dict] = []
        self._error: SnapshotWriteError | None = None
        self._reported = False  # the failure was raised to the caller already
        # the run file (an open h5py.File), built part by part as the parts are written (in
        # the background thread), so that `close` only adds the rows and renames it
        # (`_add_to_run_file`); None until the first part, False once given up (then
        # `close` consolidates)
        self._building = False if append else None
        if append:
            if not self.journal.is_dir():
                raise ValueError(f"{self.path}: no journal to append to (truncate_copy first)")
            with _Source(self.path) as src:
                root = dict(src.raw_attrs)
                self.n_snapshots = len(src.groups)
                if src.base_snapshots is not None:
                    root["base_snapshots"] = src.base_snapshots
                self._rows.append(src.diagnostics())
        else:
            _remove_dir(self.journal)
            self.journal.mkdir(parents=True)
            root = {"jspmhd_version": _version(), "schema_version": SCHEMA_VERSION,
                    "problem": problem or "", "ndim": config.ndim,
                    "energy_variable": config.energy_variable,
                    "config": json.dumps(config_to_dict(config))}
            self.n_snapshots = 0
        root["schema_version"] = SCHEMA_VERSION
        for key, value in (attrs or {}).items():
            root[key] = _encode(value)
        self.attrs = root
        self._write_header()

    def _write_header(self) -> None:
        def fill(f):
            for key, value in self.attrs.items():
                f.attrs[key] = value
        _atomic_h5(self.journal / _HEADER, fill, self.fsync)

    def write_snapshot(self, particles: Particles, *, time: float, step: int,
                       config: Config | None = None, div_B=None, rates=None,
                       rows: dict | None = None, on_written=None) -> int:
        """Write a snapshot (one part file, atomically; in the background thread if the
        writer has one); returns its index.

        Args:
            particles: the state (its cache h, rho, pressure is what is written).
            time, step: simulation time and step number.
            config: the config in use (its neighbour capacity is stored; restart needs it).
            div_B: per-particle SPH div B (N,) of the last evaluation (optional).
            rates: the carried `jspmhd.integrate.Rates` (optional; restart needs them).
            rows: the diagnostics rows since the previous snapshot (dict of arrays with a
                common leading length), stored with it.
            on_written: called with no arguments once the part is on disk.

        Raises: `SnapshotWriteError` (an OSError) for this or an earlier snapshot's write.
        """
        self._raise_failed()
        if "n_particles" not in self.attrs:
            self.attrs["n_particles"] = particles.n
            self.attrs["dtype"] = str(np.asarray(particles.x).dtype)
            self._write_header()
        index = self.n_snapshots
        # host copies now (the device arrays may be donated or overwritten by later steps)
        data = {name: np.asarray(getattr(particles, name)) for name in _STATE}
        data.update(B=data["Brho"] * data["rho"][:, None],
                    u=internal_energy_on_host(data["energy"], data["v"], data["Brho"],
                                              data["rho"], particles.energy_variable),
                    P=np.asarray(particles.pressure))
        if div_B is not None:
            data["divB"] = np.asarray(div_B)
        host_rates = None if rates is None else {
            name: np.asarray(getattr(rates, name)) for name in (*_RATES, "dt")}
        host_rows = {key: np.asarray(value) for key, value in (rows or {}).items()}
        neighbours = None if config is None else json.dumps(
            _capacity_to_dict(config.neighbours))

        def fill(f):
            g = f.create_group(_PART_GROUP)
            g.attrs["time"] = float(time)
            g.attrs["step"] = int(step)
            if neighbours is not None:
                g.attrs["neighbours"] = neighbours
            for name, value in data.items():
                _write_dataset(g, name, value)
            if host_rates is not None:
                r = g.create_group("rates")
                for name, value in host_rates.items():
                    _write_dataset(r, name, value)
            d = f.create_group("diagnostics")
            for key, value in host_rows.items():
                _write_dataset(d, key, value)

        def job():
            try:
                _write_part(self.journal / _part_name(index), fill, self.fsync)
            except OSError as err:
                reason = getattr(err, "strerror", None) or str(err).splitlines()[0]
                held = f"snapshots 0-{index - 1}" if index else "no snapshot"
                raise SnapshotWriteError(
                    f"{self.path}: could not write snapshot {index} at t = {float(time):.6g} "
                    f"({reason}); the output holds {held} (readable; free space and resume "
                    "it)", index) from None
            self._add_to_run_file(index)
            if on_written is not None:
                on_written()

        self.n_snapshots = index + 1
        self._rows.append(host_rows)
        if self._pool is None:
            try:
                job()
            except SnapshotWriteError as err:
                self._error = err
                self._reported = True
                raise
        else:
            self._pending.append(self._pool.submit(job))
        return index

    def _raise_failed(self, block: bool = False) -> None:
        """Collect the finished background writes (all of them with ``block``); raise the
        first failure. After a failure no further part is written."""
        still = []
        for future in self._pending:
            if not (block or future.done()):
                still.append(future)
                continue
            err = future.exception()
            if err is not None and self._error is None:
                if not isinstance(err, SnapshotWriteError):
                    raise err
                self._error = err
        self._pending = still
        if self._error is not None:
            self._reported = True
            raise self._error

    def _add_to_run_file(self, index: int) -> None:
        """Copy part ``index``, just written, into the run file being built in the journal
        (`_BUILDING`; in the writer's thread, while the run computes): the consolidation's
        per-part work (open, copy, close: ~2.5 ms each, a third of a second for Brio-Wu's 101
        parts) is then done by the time the run ends. Any failure only gives the building
        up: `close` then consolidates from the parts, as after a killed run."""
        if self._building is False:
            return
        try:
            if self._building is None:
                self._building = h5py.File(self.journal / _BUILDING, "w")
                self._building.create_group("snapshots")
            snapshots = self._building["snapshots"]
            if len(snapshots) != index:
                raise ValueError("parts out of order")
            with h5py.File(self.journal / _part_name(index), "r") as part:
                part.copy(part[_PART_GROUP], snapshots, name=f"{index:06d}")
        except Exception:  # (not a failed snapshot: the parts are the run)
            self._give_up_building()

    def _give_up_building(self) -> None:
        if isinstance(self._building, h5py.File):
            with contextlib.suppress(Exception):
                self._building.close()
        self._building = False
        with contextlib.suppress(OSError):
            (self.journal / _BUILDING).unlink()

    def _finish_run_file(self, rows: dict) -> bool:
        """Complete the built run file (root attributes, diagnostics rows), sync it and
        rename it to the run's path, then remove the journal. False (nothing renamed) where
        it does not hold exactly the journal's snapshots or cannot be completed."""
        build = self._building
        if not isinstance(build, h5py.File) or len(build["snapshots"]) != self.n_snapshots:
            self._give_up_building()
            return False
        try:
            _fill_run_file(build, self.attrs, None, rows)
            build.close()
            _commit(self.journal / _BUILDING, Path(self.path), self.fsync)
        except Exception:
            self._give_up_building()
            return False
        self._building = False
        _remove_dir(self.journal)
        return True

    def wait(self) -> None:
        """Block until every snapshot submitted so far is on disk; raise a failed write's
        `SnapshotWriteError`."""
        self._raise_failed(block=True)

    def close(self) -> None:
        """Wait for the pending writes, then consolidate the journal into the run file
        (atomically) and remove it. A failed snapshot write not yet raised is raised after
        the consolidation (the file then holds the snapshots before it); if the file cannot
        be written (e.g. a full disk) the journal is kept, still readable and resumable, and
        OSError is raised."""
        if self.closed:
            return
        self.closed = True
        reported = self._reported
        failed = None
        try:
            self.wait()
        except SnapshotWriteError as err:
            failed = err
        finally:
            if self._pool is not None:
                self._pool.shutdown(wait=True)
        # every part on disk: the writer's rows are theirs (else they are read back)
        rows = _join_rows(self._rows) if failed is None and self._error is None else None
        if rows is None or not self._finish_run_file(rows):
            self._give_up_building()  # (nothing to finish after a failed write)
            consolidate(self.path, fsync=self.fsync, diagnostics=rows,
                        n_snapshots=self.n_snapshots)
        if failed is not None and not reported:
            raise failed

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()


# --------------------------------------------------------------------------------------
# the journal of a run (crash-safe writing) and the reader that sees journals and files alike

_HEADER = "header.h5"
# the run file while the writer builds it (ignored by readers, removed with the journal)
_BUILDING = "run.building.h5"
_BASE = "base.h5"
_PART_GROUP = "snapshot"


def journal_path(path) -> Path:
    """The journal directory of run file ``path`` (``path + ".parts"``): it exists while a
    run writes and after a run was killed; `read` prefers it to the file."""
    return Path(str(path) + ".parts")


def _part_name(index: int) -> str:
    return f"{index:06d}.h5"


def _sync_dir(path: Path) -> None:
    try:
        fd = os.open(str(path), os.O_RDONLY)
    except OSError:
        return
    try:
        os.fsync(fd)
    except OSError:
        pass
    finally:
        os.close(fd)


def _atomic_h5(target: Path, fill, fsync: bool) -> None:
    """Write an HDF5 file through ``fill(h5py.File)`` to a temporary name, sync it, and rename
    it to ``target`` (readers see the old file or the whole new one, never a part)."""
    target = Path(target)
    tmp = target.with_name(target.name + ".tmp")
    try:
        with h5py.File(tmp, "w") as f:
            fill(f)
        _commit(tmp, target, fsync)
    except BaseException:
        with contextlib.suppress(OSError):
            tmp.unlink()
        raise


def _commit(tmp: Path, target: Path, fsync: bool) -> None:
    """Make the closed file ``tmp`` the file ``target``: synced (with ``fsync``), renamed
    (atomically), and the rename synced in the directory."""
    if fsync:
        with open(tmp, "rb+") as fh:
            os.fsync(fh.fileno())
    os.replace(tmp, target)
    if fsync:
        _sync_dir(Path(target).parent)


def _write_dataset(group: h5py.Group, name: str, value) -> None:
    """``group.create_dataset(name, data=value)`` (a contiguous dataset of value's type and
    shape) through h5py's low-level API: the same dataset, written in about half the time
    (h5py's high-level path costs ~0.3 ms per dataset; a snapshot part has ~40 of them)."""
    value = np.asarray(value, order="C")  # (ascontiguousarray would make a 0-d array 1-d)
    space = (h5py.h5s.create(h5py.h5s.SCALAR) if value.ndim == 0
             else h5py.h5s.create_simple(value.shape))
    dataset = h5py.h5d.create(group.id, name.encode(), h5py.h5t.py_create(value.dtype,
                                                                         logical=True), space)
    dataset.write(h5py.h5s.ALL, h5py.h5s.ALL, value)


def _write_part(target: Path, fill, fsync: bool) -> None:
    """One snapshot part (`_atomic_h5`; a seam for tests that simulate a full disk)."""
    _atomic_h5(target, fill, fsync)


class _Source:
    """An open run: a run file, or the journal of an unfinished run (header, an optional
    base file with ``base_snapshots`` of its snapshots in use, then parts 000000.h5, ...).

    Attributes: raw_attrs (root attributes as stored), groups (the snapshot groups in order),
    journal (bool), files (the open h5py files).
    """

    def __init__(self, path):
        self.path = str(path)
        self.files: list[h5py.File] = []
        journal = journal_path(path)
        # a journal counts once its header or base is in place (a kill between creating the
        # directory and writing them leaves an empty one: the file, if any, is the run)
        self.journal = journal.is_dir() and ((journal / _HEADER).exists()
                                             or (journal / _BASE).exists())
        self.base_snapshots = None
        try:
            if self.journal:
                self._open_journal()
            else:
                f = self._open_file(self.path, missing="no such file")
                self._check_run(f, self.path)
                self.raw_attrs = dict(f.attrs)
                snaps = f["snapshots"]
                self.groups = [snaps[k] for k in sorted(snaps)]
                self.diag_sources = [(f.get("diagnostics", {}), None)]
        except BaseException:
            self.close()
            raise

    def _open_file(self, path, missing):
        if not os.path.exists(path):
            raise FileNotFoundError(f"{path}: {missing}")
        try:
            f = h5py.File(path, "r")
        except OSError as err:
            reason = str(err).split("(", 1)[-1].rstrip(")") if "(" in str(err) else str(err)
            raise ValueError(f"{path}: not a readable HDF5 file ({reason})") from None
        self.files.append(f)
        return f

    def _check_run(self, f, path, snapshots: bool = True) -> None:
        if "jspmhd_version" not in f.attrs:
            raise ValueError(f"{path}: not a jspmhd run file (no jspmhd_version attribute)")
        version = int(f.attrs.get("schema_version", 1))
        if version > SCHEMA_VERSION:
            raise ValueError(
                f"{path}: written by jspmhd {_decode(f.attrs['jspmhd_version'])} in file schema "
                f"{version}; this jspmhd ({_version()}) reads schema <= {SCHEMA_VERSION}: "
                "upgrade jspmhd")
        if snapshots and "snapshots" not in f:
            raise ValueError(f"{path}: not a jspmhd run file (no /snapshots group)")

    def _open_journal(self):
        journal = journal_path(self.path)
        base_attrs: dict = {}
        self.groups, self.diag_sources = [], []
        base = journal / _BASE
        n_base = 0
        header = None
        if (journal / _HEADER).exists():
            header = self._open_file(str(journal / _HEADER), "no such file")
            self._check_run(header, str(journal / _HEADER), snapshots=False)
        if base.exists():
            f = self._open_file(str(base), "no such file")
            self._check_run(f, str(base))
            base_attrs = dict(f.attrs)
            snaps = f["snapshots"]
            names = sorted(snaps)
            use = len(names)
            if header is not None and "base_snapshots" in header.attrs:
                use = min(use, int(header.attrs["base_snapshots"]))
            self.groups = [snaps[k] for k in names[:use]]
            n_base = use
            last_step = int(self.groups[-1].attrs["step"]) if self.groups else -1
            self.diag_sources.append((f.get("diagnostics", {}), last_step))
        self.raw_attrs = {**base_attrs, **(dict(header.attrs) if header is not None else {})}
        self.raw_attrs.pop("base_snapshots", None)
        self.base_snapshots = n_base if base.exists() else None
        index = n_base
        while (journal / _part_name(index)).exists():
            try:
                f = h5py.File(journal / _part_name(index), "r")
            except OSError:
                break  # a part damaged outside our control (e.g. no fsync): stop before it
            self.files.append(f)
            self.groups.append(f[_PART_GROUP])
            self.diag_sources.append((f["diagnostics"], None))
            index += 1

    @property
    def attrs(self) -> dict:
        return {k: _decode(v) for k, v in self.raw_attrs.items()}

    def diagnostics(self) -> dict[str, np.ndarray]:
        """The time series: every source's rows (the base's up to its last used step)."""
        pieces = []
        for group, last_step in self.diag_sources:
            keep = None
            if last_step is not None and "step" in group:
                keep = int(np.sum(group["step"][()] <= last_step))
            pieces.append({key: ds[()] if keep is None else ds[()][:keep]
                           for key, ds in group.items()})
        return _join_rows(pieces)

    def close(self) -> None:
        for f in self.files:
            with contextlib.suppress(Exception):
                f.close()
        self.files = []

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()


def _join_rows(pieces: list[dict]) -> dict[str, np.ndarray]:
    """Diagnostics rows (dicts of arrays, each with a common leading length) joined in
    order, key by key: the time series of a run's snapshots, read from its parts
    (`_Source.diagnostics`) or held by its writer (`Writer.close`)."""
    joined: dict[str, list] = {}
    for piece in pieces:
        for key, value in piece.items():
            joined.setdefault(key, []).append(np.asarray(value))
    return {k: np.concatenate(v) for k, v in joined.items()}


def _write_run_file(target: Path, src: _Source, fsync: bool, n: int | None = None,
                    diagnostics: dict | None = None) -> None:
    """The single-file form of ``src`` (its first ``n`` snapshots, all if None, and their
    diagnostics rows: ``diagnostics`` where given, else read from ``src``), written
    atomically to ``target``."""
    groups = src.groups if n is None else src.groups[:n]
    diag = src.diagnostics() if diagnostics is None else diagnostics
    if n is not None and groups and "step" in diag:
        keep = int(np.sum(diag["step"] <= int(groups[-1].attrs["step"])))
        diag = {k: v[:keep] for k, v in diag.items()}

    _atomic_h5(target, lambda f: _fill_run_file(f, src.raw_attrs, groups, diag), fsync)


def _fill_run_file(f: h5py.File, raw_attrs: dict, groups, diag: dict) -> None:
    """The run file's contents: root attributes (as stored), the snapshot ``groups`` copied
    into /snapshots (None: the file holds them already) and the diagnostics rows."""
    for key, value in raw_attrs.items():
        f.attrs[key] = value
    f.attrs["schema_version"] = SCHEMA_VERSION
    if groups is not None:
        snaps = f.create_group("snapshots")
        for i, g in enumerate(groups):
            g.file.copy(g, snaps, name=f"{i:06d}")
    d = f.create_group("diagnostics")
    for key, value in diag.items():
        d.create_dataset(key, data=value, maxshape=(None,) + value.shape[1:], chunks=True)


def consolidate(path, *, fsync: bool = True, diagnostics: dict | None = None,
                n_snapshots: int | None = None) -> bool:
    """Turn the journal of run ``path`` (an unfinished or killed run) into the single run file,
    atomically, and remove the journal. Returns False if there was no journal.

    ``diagnostics`` (the writer's own copy of every row the journal holds, with
    ``n_snapshots`` the number of snapshots it wrote them for) saves reading the rows back
    from each part; they are used only if the journal holds exactly that many snapshots.

    Raises OSError (the journal is kept, still readable) if the file cannot be written.
    """
    journal = journal_path(path)
    if not journal.is_dir():
        return False
    try:
        with _Source(path) as src:
            if n_snapshots is None or len(src.groups) != n_snapshots:
                diagnostics = None
            _write_run_file(Path(path), src, fsync, diagnostics=diagnostics)
    except OSError as err:
        raise OSError(f"{path}: could not write the run file ({err.strerror or err}); the "
                      f"run is kept in {journal} (readable; resume it to finish)") from None
    _remove_dir(journal)
    return True


def _remove_dir(path: Path) -> None:
    """Remove a journal: renamed first (atomic), so that a kill while it is deleted never
    leaves a partial journal that readers would take for the run."""
    if not path.exists():
        return
    trash = path.with_name(path.name + ".old")
    if trash.exists():
        shutil.rmtree(trash, ignore_errors=True)
    os.replace(path, trash)
    shutil.rmtree(trash, ignore_errors=True)


@dataclasses.dataclass
class RunData:
    """The contents of a run file (`read`).

    Attributes:
        path: the file.
        attrs: root attributes (JSON ones decoded; ``config`` is a dict).
        snapshots: list of dicts, one per snapshot: ``time``, ``step``, ``neighbours``, the
            datasets (x, v, B, m, rho, u, P, h, divB, Brho, energy, alpha, alpha_B, alpha_u,
            psi, fixed) and ``rates`` (dict) if stored; only time/step if read without arrays.
        diagnostics: dict of numpy arrays (time series).
        unfinished: True if it was read from the journal of a run that has not finished
            (killed, or still running): `jspmhd.resume` continues it.
    """

    path: str
    attrs: dict[str, Any]
    snapshots: list[dict[str, Any]]
    diagnostics: dict[str, np.ndarray]
    unfinished: bool = False

    @property
    def times(self) -> np.ndarray:
        """Snapshot times (n_snapshots,)."""
        return np.asarray([s["time"] for s in self.snapshots], dtype=float)

    @property
    def config(self) -> dict[str, Any]:
        return self.attrs.get("config") or {}

    def make_config(self, index: int = -1) -> Config | None:
        """The `Config` rebuilt from the stored JSON (with the neighbour capacity of snapshot
        ``index``), or None if it cannot be rebuilt (e.g. an unregistered EOS)."""
        d = dict(self.config)
        if self.snapshots and self.snapshots[index].get("neighbours") is not None:
            d["neighbours"] = self.snapshots[index]["neighbours"]
        try:
            return config_from_dict(d, dtype=_dtype(self.attrs))
        except (ValueError, KeyError, TypeError):
            return None


def _dtype(attrs):
    name = attrs.get("dtype")
    return None if name in (None, "float64") else jnp.dtype(name)


def _snapshot(g: h5py.Group, arrays: bool) -> dict[str, Any]:
    s: dict[str, Any] = {"time": float(g.attrs["time"]), "step": int(g.attrs["step"]),
                         "neighbours": _decode(g.attrs.get("neighbours", "null"))}
    if arrays:
        for name, ds in g.items():
            if isinstance(ds, h5py.Dataset):
                s[name] = ds[()]
        if "rates" in g:
            s["rates"] = {name: ds[()] for name, ds in g["rates"].items()}
    return s


def read(path, *, snapshots: bool = True) -> RunData:
    """Read a run file (or the journal of an unfinished or killed run, see `Writer`).

    Args:
        path: the HDF5 file.
        snapshots: load the snapshot arrays (False: only their time and step).

    Returns: `RunData` (attrs, snapshots, diagnostics).
    Raises: FileNotFoundError, or ValueError (one line) if it is not a readable jspmhd run
    file (truncated, foreign, or from a newer file schema).
    """
    with _Source(path) as src:
        snaps = [_snapshot(g, snapshots) for g in src.groups]
        return RunData(path=str(path), attrs=src.attrs, snapshots=snaps,
                       diagnostics=src.diagnostics(), unfinished=src.journal)


def _particles(s: dict, energy_variable: str) -> Particles:
    return Particles(
        x=jnp.asarray(s["x"]), v=jnp.asarray(s["v"]), m=jnp.asarray(s["m"]),
        Brho=jnp.asarray(s["Brho"]), energy=jnp.asarray(s["energy"]), h=jnp.asarray(s["h"]),
        rho=jnp.asarray(s["rho"]), alpha=jnp.asarray(s["alpha"]),
        alpha_B=jnp.asarray(s["alpha_B"]), alpha_u=jnp.asarray(s["alpha_u"]),
        pressure=jnp.asarray(s["P"]), fixed=jnp.asarray(s["fixed"], bool),
        energy_variable=energy_variable,
        psi=jnp.asarray(s["psi"]) if "psi" in s else None,  # older files: zeros
    )


def _index(n: int, index: int, path) -> int:
    if n == 0:
        raise ValueError(f"{path}: the file holds no snapshots")
    if not -n <= index < n:
        raise ValueError(f"--snapshot: index {index} out of range; the file has {n} "
                         f"snapshots (0 to {n - 1})")
    return index % n


def read_snapshot(path, index: int = -1) -> dict[str, Any]:
    """One snapshot of a run file with its arrays (a dict as in `RunData.snapshots`)."""
    with _Source(path) as src:
        return _snapshot(src.groups[_index(len(src.groups), index, path)], True)


def load_particles(path, index: int = -1) -> tuple[Particles, Config | None]:
    """The `Particles` of snapshot ``index`` (default the last) and the run's `Config` (None
    if it cannot be rebuilt from the stored JSON)."""
    data = read(path, snapshots=False)
    i = _index(len(data.snapshots), index, path)
    particles = _particles(read_snapshot(path, i), data.attrs.get("energy_variable", "total"))
    return particles, data.make_config(i)


def load_restart(path, index: int = -1) -> dict[str, Any]:
    """Everything a restart needs from snapshot ``index``.

    Returns: dict with particles, config (or None), rates (`jspmhd.integrate.Rates`), time,
    step, div_B, index (non-negative) and attrs (root attributes).
    """
    from .integrate import Rates

    data = read(path, snapshots=False)
    i = _index(len(data.snapshots), index, path)
    s = read_snapshot(path, i)
    if "rates" not in s:
        raise ValueError(f"{path}: snapshot {i} has no stored rates; cannot restart from it")
    rates = Rates(**{k: jnp.asarray(s["rates"][k]) for k in (*_RATES, "dt")
                     if k in s["rates"] or k not in _OPTIONAL})
    return dict(
        particles=_particles(s, data.attrs.get("energy_variable", "total")),
        config=data.make_config(i), rates=rates, time=s["time"], step=s["step"],
        div_B=jnp.asarray(s.get("divB", np.zeros(len(s["m"])))), index=i, attrs=data.attrs,
    )


def truncate_copy(src, dst, index: int, *, fsync: bool = True) -> None:
    """Prepare the journal of run ``dst`` so that it holds snapshots 0..``index`` of run
    ``src`` and their diagnostics rows, ready for ``Writer(dst, append=True)`` (a restart).

    In place (``dst`` is ``src``) nothing is copied: a run file becomes the journal's base
    (renamed), and a journal drops its parts after ``index``. Every step leaves a readable
    run behind if the process is killed.
    """
    same = Path(src).resolve() == Path(dst).resolve()
    journal = journal_path(dst)
    with _Source(src) as source:
        n = len(source.groups)
        index = _index(n, index, src)
        attrs = dict(source.raw_attrs)
        was_journal = source.journal
        n_base = source.base_snapshots
        if not same:
            _remove_dir(journal)
            journal.mkdir(parents=True)
            _write_run_file(journal / _BASE, source, fsync, n=index + 1)
            n_base = index + 1
    if same and not was_journal:
        journal.mkdir(parents=True, exist_ok=True)
        os.replace(src, journal / _BASE)  # O(1); the base file is never modified
        n_base = n
    if same and was_journal:
        # the parts after index (and stray ones), the last first: a kill on the way leaves
        # a contiguous run of parts, i.e. a shorter but consistent run
        later = [int(p.stem) for p in journal.glob("[0-9]*.h5") if p.stem.isdigit()]
        for k in sorted((k for k in later if k > index), reverse=True):
            (journal / _part_name(k)).unlink()
    header = dict(attrs)
    if n_base is not None:
        header["base_snapshots"] = min(n_base, index + 1)

    def fill(f):
        for key, value in header.items():
            f.attrs[key] = value

    _atomic_h5(journal / _HEADER, fill, fsync)

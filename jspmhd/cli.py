"""The ``jspmhd`` command line.

    jspmhd list
    jspmhd run PROBLEM [--resolution N] [--t-end T] [--output-every DT] [--out FILE.h5]
                       [--set key=value ...] [--dtype float32|float64] [--no-plot]
    jspmhd run [PROBLEM] --restart FILE.h5 [--t-end T] [--out FILE.h5] [--no-plot]
    jspmhd info FILE.h5
    jspmhd plot FILE.h5 [--snapshot K] [--field rho] [--out PNG] [--no-exact]
    jspmhd plot FILE.h5 --diagnostics [--out PNG]

Bad arguments print one line ``jspmhd: error: ...`` on stderr and exit with status 2.
"""

from __future__ import annotations

import argparse
import contextlib
import gc
import json
import math
import sys
import time as _time
import warnings

__all__ = ["main", "console_main"]

# set by `console_main`: the time table then reports the imports of this process
_IN_PROCESS_OF_ITS_OWN = False


class UsageError(Exception):
    """A bad command-line argument (exit status 2)."""


class _Parser(argparse.ArgumentParser):
    def error(self, message):  # one line, no usage dump
        raise UsageError(message)


def _err(msg: str) -> None:
    print(msg, file=sys.stderr)


def _parse_value(text: str):
    """A --set value: int, float, true/false, JSON list/dict, or the string itself."""
    low = text.strip().lower()
    if low in ("true", "false"):
        return low == "true"
    for conv in (int, float):
        try:
            return conv(text)
        except ValueError:
            pass
    if text.strip()[:1] in "[{":
        try:
            return json.loads(text)
        except ValueError:
            pass
    return text


def _parse_sets(items) -> dict:
    out = {}
    for item in items or []:
        if "=" not in item:
            raise UsageError(f"--set: expected key=value, got {item!r}")
        key, value = item.split("=", 1)
        key = key.strip()
        if not key:
            raise UsageError(f"--set: empty key in {item!r}")
        out[key] = _parse_value(value)
    return out


def _positive(name: str, value, *, allow_none=True):
    if value is None and allow_none:
        return None
    if not (isinstance(value, int | float) and math.isfinite(value) and value > 0):
        raise UsageError(f"{name}: must be a positive number, got {value}")
    return value


def _build_parser() -> _Parser:
    p = _Parser(prog="jspmhd", description="Differentiable SPMHD in JAX.")
    from . import __version__

    p.add_argument("--version", action="version", version=f"jspmhd {__version__}")
    sub = p.add_subparsers(dest="command", metavar="{list,run,info,plot}")

    sub.add_parser("list", help="list the problems with their parameters")

    r = sub.add_parser("run", help="run a problem (writes HDF5 and a PNG)")
    r.add_argument("problem", nargs="?", help="problem name (see `jspmhd list`)")
    r.add_argument("--resolution", type=float, default=None,
                   help="particles per side / per unit length (problem default)")
    r.add_argument("--t-end", type=float, default=None, help="end time (problem default)")
    r.add_argument("--output-every", type=float, default=None,
                   help="snapshot interval (default t_end/10)")
    # (--output too: argparse would otherwise read it as an abbreviation of --output-every)
    r.add_argument("--out", "--output", dest="out", default=None,
                   help="HDF5 output file (default PROBLEM.h5)")
    r.add_argument("--restart", default=None, metavar="FILE.h5",
                   help="continue the run in FILE.h5 from its last snapshot")
    r.add_argument("--set", action="append", default=[], metavar="key=value",
                   help="config parameter (e.g. courant=0.2, viscosity.alpha_min=0.05) or "
                        "problem parameter; repeatable")
    r.add_argument("--dtype", default=None,
                   help="float64 (the default on CPU) or float32 (the default on GPUs); the "
                        "h-solve tolerance follows the dtype")
    r.add_argument("--devices", type=int, default=None, metavar="N",
                   help="shard the particles over N devices (default: one device)")
    r.add_argument("--distributed", action="store_true",
                   help="join a multi-process run (jax.distributed.initialize; coordinator, "
                        "process count and id from JAX_COORDINATOR_ADDRESS, "
                        "JAX_NUM_PROCESSES, JAX_PROCESS_ID or SLURM)")
    r.add_argument("--no-plot", action="store_true", help="do not write a PNG")
    r.add_argument("--quiet", action="store_true", help="no progress output")

    i = sub.add_parser("info", help="summarise a run file")
    i.add_argument("file")

    pl = sub.add_parser("plot", help="plot a snapshot of a run file")
    pl.add_argument("file")
    pl.add_argument("--snapshot", type=int, default=-1, help="snapshot index (default last)")
    pl.add_argument("--field", default=None, help="field to plot (default rho)")
    pl.add_argument("--out", "--output", dest="out", default=None,
                    help="PNG file (default FILE.png)")
    pl.add_argument("--nx", type=int, default=256, help="map resolution (2D)")
    pl.add_argument("--diagnostics", action="store_true",
                    help="plot the diagnostics time series (energies, div B) instead")
    pl.add_argument("--no-exact", action="store_true",
                    help="1D: do not overlay the exact Riemann solution")
    return p


# ----------------------------------------------------------------------------------------


def _cmd_list(args) -> int:
    from .problems import PROBLEMS

    for name in sorted(PROBLEMS):
        spec = PROBLEMS[name]
        dim = f"{spec.ndim}D, " if spec.ndim else ""
        print(f"{name:<16} {spec.description} ({dim}t_end = {spec.t_end:g})")
        params = {k: v for k, v in spec.parameters.items() if k != "config"}
        if params:
            text = ", ".join(f"{k}={v!r}" if isinstance(v, str) else f"{k}={v:g}"
                             if isinstance(v, float) else f"{k}={v}" for k, v in params.items())
            print(f"{'':<16}   parameters: {text}")
    return 0


def _log(msg: str) -> None:
    print(msg, file=sys.stderr, flush=True)


@contextlib.contextmanager
def _precision(dtype: str):
    """JAX's 64-bit mode on for float64, off for float32 (as ``JSPMHD_FLOAT32=1``) while the
    command runs, so that every array of the run has that precision; restored afterwards."""
    import jax

    previous = jax.config.jax_enable_x64
    jax.config.update("jax_enable_x64", dtype == "float64")
    try:
        with warnings.catch_warnings():
            warnings.filterwarnings("ignore", message="Explicitly requested dtype")
            yield
    finally:
        jax.config.update("jax_enable_x64", previous)


def _cmd_run(args) -> int:
    if args.dtype not in (None, "float32", "float64"):
        raise UsageError(f"--dtype: unknown {args.dtype!r}; allowed: float32, float64")
    if args.devices is not None and args.devices < 1:
        raise UsageError(f"--devices: must be a positive integer, got {args.devices}")
    if args.distributed:  # before anything starts a JAX backend
        from .sharding import initialize

        initialize()
    from . import default_dtype

    args.dtype_given = args.dtype is not None
    dtype = args.dtype = args.dtype or default_dtype()
    if args.restart is not None:
        from . import io as _io

        dtype = _io.read(args.restart, snapshots=False).attrs.get("dtype", "float64")
    with _precision(dtype):
        return _run_command(args)


def _devices(args):
    """The ``devices`` argument of `jspmhd.run`: --devices N, or every device of a
    multi-process run, or None (one device)."""
    if args.devices is not None:
        return args.devices
    import jax

    return None if jax.process_count() == 1 else len(jax.devices())


def _run_command(args) -> int:
    from . import _IMPORT_START
    from . import problems as _problems
    from ._timing import format_table, phase_clock
    from .simulation import resume, run

    # the time table's clock: from the imports in a process of its own (`console_main`),
    # else (a notebook or test calling `main`) from this command's start
    origin, phases = _time.perf_counter(), {}
    if _IN_PROCESS_OF_ITS_OWN:
        phases["import"] = {"wall": origin - _IMPORT_START}
        origin = _IMPORT_START

    t_end = _positive("--t-end", args.t_end)
    output_every = _positive("--output-every", args.output_every)
    log = (lambda _m: None) if args.quiet else _log

    if args.restart is not None:
        if args.resolution is not None or args.set or args.dtype_given or \
                args.output_every is not None:
            raise UsageError("--restart: cannot be combined with --resolution, --set, --dtype "
                             "or --output-every (the run continues as it was set up)")
        from . import io as _io

        info = _io.read(args.restart, snapshots=False)
        if args.problem and info.attrs.get("problem") and \
                _problems.get_problem(args.problem).name != info.attrs["problem"]:
            raise UsageError(f"--restart: {args.restart} is a run of "
                             f"{info.attrs['problem']!r}, not {args.problem!r}")
        out = args.out or args.restart
        log(f"restarting {args.restart} from t = {info.times[-1]:.6g}"
            + (f", writing {out}" if out != args.restart else ""))
        with phase_clock() as phases["run"]:
            resume(args.restart, t_end, out=out if out != args.restart else None,
                   log=log, progress=not args.quiet, devices=_devices(args))
    else:
        if not args.problem:
            raise UsageError("run: a PROBLEM is required (see `jspmhd list`) unless "
                             "--restart is given")
        try:
            spec = _problems.get_problem(args.problem)
        except ValueError as exc:
            raise UsageError(str(exc).replace("problem:", "PROBLEM:", 1)) from None
        params = spec.parameters
        kwargs, changes = {}, {}
        if args.resolution is not None:
            res = _positive("--resolution", args.resolution)
            if "resolution" not in params:
                raise UsageError(f"--resolution: the problem {spec.name} has no resolution")
            if isinstance(params["resolution"], int):
                if res != int(res):
                    raise UsageError(f"--resolution: must be a positive integer for "
                                     f"{spec.name}, got {args.resolution:g}")
                res = int(res)
            kwargs["resolution"] = res
        for key, value in _parse_sets(args.set).items():
            if key in params and key not in ("config", "resolution"):
                kwargs[key] = value
            else:
                changes[key] = value
        simple = {k: v for k, v in changes.items() if "." not in k and k != "gamma"}
        if simple:  # validate plain config keys before the (possibly slow) setup
            from ._config import Config
            from ._state import Box

            try:
                Config(box=Box([0.0], [1.0])).replace(**simple)
            except (ValueError, TypeError) as exc:
                raise UsageError(f"--set: {exc}") from None
        t_end = t_end if t_end is not None else spec.t_end
        every = output_every if output_every is not None else t_end / 10.0
        out = args.out or f"{spec.name}.h5"
        log(f"setting up {spec.name} "
            + " ".join(f"{k}={v}" for k, v in {**kwargs, **changes}.items()))
        with phase_clock() as phases["setup"]:
            try:
                particles, config = spec.setup(**kwargs, **changes)
            except (TypeError, ValueError) as exc:
                if not (changes or kwargs):
                    raise
                # a setup's message names its parameter; --resolution is one of them
                given = "--resolution" if str(exc).startswith("resolution:") else "--set"
                raise UsageError(f"{given}: {exc}") from None
        metadata = {"problem_parameters": {**kwargs, **changes}, "dtype": args.dtype}
        riemann = spec.riemann_problem(config, **kwargs)
        if riemann is not None:  # plots overlay the exact solution
            metadata["riemann"] = riemann
        log(f"{particles.n} particles, {config.ndim}D, t_end = {t_end:g}, snapshots every "
            f"{every:g}, writing {out}")
        with phase_clock() as phases["run"]:
            run(particles, config, t_end, output_every=every, out=out, problem=spec.name,
                metadata=metadata, log=log, progress=not args.quiet, devices=_devices(args))
    import jax

    if jax.process_index() != 0:  # process 0 wrote the file and reports
        return 0
    print(f"wrote {out}")
    if not args.no_plot:
        from .plotting import plot_snapshot

        with phase_clock() as phases["plot"]:
            png = plot_snapshot(out, -1)
        print(f"wrote {png}")
    # where the time went (as Phantom's timers): JAX's tracing, lowering, XLA compilation
    # and compilation-cache loads per phase; "other" ran the compiled steps, wrote files
    log(format_table(phases, total=_time.perf_counter() - origin))
    return 0


def _cmd_info(args) -> int:
    from . import io as _io

    data = _io.read(args.file, snapshots=False)
    a = data.attrs
    print(f"file:        {args.file}")
    print(f"problem:     {a.get('problem') or '-'}   (jspmhd {a.get('jspmhd_version', '?')})")
    print(f"particles:   {a.get('n_particles', '?')}, {a.get('ndim', '?')}D, "
          f"dtype {a.get('dtype', '?')}, energy variable {a.get('energy_variable', '?')}")
    if a.get("problem_parameters"):
        print(f"parameters:  {a['problem_parameters']}")
    if data.unfinished:
        print(f"status:      unfinished: read from the journal {args.file}.parts (the run was "
              f"killed or is running); `jspmhd run --restart {args.file}` continues it")
    times = data.times
    if len(times):
        last = data.snapshots[-1]
        print(f"snapshots:   {len(times)} (t = {times[0]:.6g} to {times[-1]:.6g}), "
              f"step {last['step']}; t_end {a.get('t_end', '?')}")
    else:
        print("snapshots:   0")
    cfg = dict(data.config)
    box = cfg.pop("box", None)
    nb = cfg.pop("neighbours", None)
    if box:
        print(f"box:         {box['lower']} to {box['upper']}, periodic {box['periodic']}")
    if cfg:
        print("config:      " + ", ".join(f"{k}={v}" for k, v in cfg.items()))
    if nb:
        print(f"neighbours:  {nb}")
    d = data.diagnostics
    if "total_energy" in d and len(d["total_energy"]):
        e = d["total_energy"]
        rel = (e[-1] - e[0]) / abs(e[0]) if e[0] != 0 else float("nan")
        print(f"diagnostics: {len(e)} rows; total energy {e[0]:.10g} -> {e[-1]:.10g} "
              f"(relative change {rel:.3g})")
        parts = [k for k in ("kinetic_energy", "thermal_energy", "magnetic_energy")
                 if k in d and len(d[k])]
        if parts:
            print("             " + ", ".join(
                f"{k.split('_')[0]} {d[k][0]:.6g} -> {d[k][-1]:.6g}" for k in parts))
        if cfg.get("cleaning", "none") != "none" and "cleaning_energy" in d:
            c = d["cleaning_energy"]
            print(f"             cleaning ({cfg['cleaning']}): energy {c[0]:.3g} -> {c[-1]:.3g}, "
                  f"largest {max(c):.3g} (included in the total)")
        if "divB_max" in d:
            print(f"             divB: mean {d['divB_mean'][-1]:.3g}, max "
                  f"{d['divB_max'][-1]:.3g} (last row)")
    return 0


def _cmd_plot(args) -> int:
    from .plotting import plot_snapshot
    from .render import FIELDS

    if args.field is not None and args.field not in FIELDS:
        raise UsageError(f"--field: unknown {args.field!r}; allowed: {', '.join(FIELDS)}")
    if args.nx < 1:
        raise UsageError(f"--nx: must be a positive integer, got {args.nx}")
    if args.diagnostics:
        from .plotting import plot_diagnostics

        png = plot_diagnostics(args.file, args.out)
    else:
        png = plot_snapshot(args.file, args.snapshot, args.field, args.out, nx=args.nx,
                            exact=False if args.no_exact else None)
    print(f"wrote {png}")
    return 0


_COMMANDS = {"list": _cmd_list, "run": _cmd_run, "info": _cmd_info, "plot": _cmd_plot}


def main(argv=None) -> int:
    """Entry point of the ``jspmhd`` command (``argv`` default: ``sys.argv[1:]``).

    Returns 0 on success; exits with status 2 on bad arguments (one line on stderr), 1 on a
    failed run, 130 on Ctrl-C.
    """
    parser = _build_parser()
    try:
        args = parser.parse_args(argv)
        if args.command is None:
            raise UsageError("a command is required; allowed: list, run, info, plot")
        return _COMMANDS[args.command](args)
    except UsageError as exc:
        _err(f"jspmhd: error: {exc}")
        raise SystemExit(2) from None
    except (ValueError, KeyError, TypeError, FileNotFoundError, OSError) as exc:
        msg = str(exc).splitlines()[0] if str(exc) else type(exc).__name__
        _err(f"jspmhd: error: {msg}")
        raise SystemExit(2) from None
    except KeyboardInterrupt:
        _err("jspmhd: interrupted")
        raise SystemExit(130) from None
    except (RuntimeError, FloatingPointError) as exc:
        msg = str(exc).splitlines()[0] if str(exc) else type(exc).__name__
        _err(f"jspmhd: error: {msg}")
        raise SystemExit(1) from None


def console_main(argv=None) -> int:
    """The ``jspmhd`` command: `main` in a process of its own. The objects that the imports
    created (jax, jspmhd), and at the end all objects, are frozen out of the cyclic garbage
    collector (`gc.freeze`): its collections during the run and at exit then do not walk
    them again (a Brio-Wu rerun: 4.7 -> 4.2 s, median of five). In-process callers (tests,
    notebooks) call `main`, which leaves the collector alone (and whose time table has no
    import row: the process's imports are not the command's)."""
    global _IN_PROCESS_OF_ITS_OWN
    _IN_PROCESS_OF_ITS_OWN = True
    gc.freeze()
    try:
        return main(argv)
    finally:
        gc.freeze()


if __name__ == "__main__":  # pragma: no cover
    sys.exit(console_main())

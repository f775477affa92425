"""Runs sharded over several devices and processes equal the single-device run.

The device count of a process is fixed when JAX starts, so the sharded runs go in fresh
processes (`tests/_sharded_check.py`) with ``--xla_force_host_platform_device_count`` (CPU
devices standing in for GPUs) or started as the processes of a ``jax.distributed`` job.
"""

import json
import os
import pathlib
import socket
import subprocess
import sys

import numpy as np
import pytest

import jspmhd
from jspmhd import io

CHECK = pathlib.Path(__file__).with_name("_sharded_check.py")
ROOT = CHECK.parents[1]
FIELDS = ("x", "v", "Brho", "energy", "h", "rho", "alpha", "alpha_B", "alpha_u")


def _env(devices: int, **extra) -> dict:
    env = dict(os.environ)
    env["XLA_FLAGS"] = (env.get("XLA_FLAGS", "")
                        + f" --xla_force_host_platform_device_count={devices}").strip()
    env["PYTHONPATH"] = os.pathsep.join([str(ROOT), env.get("PYTHONPATH", "")])
    env.update(extra)
    return env


def _check(mode: str, outdir, devices: int, *args) -> dict:
    proc = subprocess.run([sys.executable, str(CHECK), mode, str(outdir), *map(str, args)],
                          env=_env(devices), capture_output=True, text=True, timeout=1800)
    assert proc.returncode == 0, proc.stderr[-3000:]
    return json.loads(proc.stdout.strip().splitlines()[-1])


def test_mesh_arguments_are_checked():
    with pytest.raises(ValueError, match="devices: must be between 1 and"):
        jspmhd.sharding.particle_mesh(10_000)
    with pytest.raises(ValueError, match="devices: an empty sequence"):
        jspmhd.sharding.particle_mesh([])


def test_four_devices_equal_one_device_and_gradients_agree(tmp_path):
    """Two steps of `simulate` on 4 CPU devices (Orszag-Tang 32^2), with the particle arrays
    partitioned by XLA and in the slab decomposition, equal one device to round-off in every
    field, the state stays sharded, and the gradient of a loss through the run (w.r.t. the
    tensile eps) is the single-device one; an uneven split is refused with a clear error."""
    report = _check("quick", tmp_path, 4)
    assert report["devices"] == 4
    assert "'particles'" in report["sharded"] and "P('particles'" in report["sharded"]
    for field, err in report["fields"].items():
        assert err <= 1e-12, (field, err)
    g1, g4 = report["grad"]
    assert g1 != 0 and abs(g4 - g1) <= 1e-12 * abs(g1)
    assert abs(report["loss"][1] - report["loss"][0]) <= 1e-12 * abs(report["loss"][0])
    assert report["uneven"].startswith("devices: 1023 particles do not split evenly over 4")
    # benchmarks/bench_sharding.py at toy size: each device holds a quarter of the state and
    # receives the rest of the neighbour data by all-gathers
    one, four = report["bench"]
    assert (one["devices"], four["devices"]) == (1, 4)
    assert four["own_state"] == one["own_state"] / 4
    assert four["argument"] < one["argument"] and one["gathered"] == 0 < four["gathered"]
    # the slab decomposition with halos: the same fields, gradient and right-hand side as
    # one device on the same particles, and a halo check that fires when a particle leaves
    # the halos' reach
    assert report["order_is_permutation"] and report["halo_rows"] > 0
    assert "P('particles'" in report["halo_sharded"]
    for field, err in {**report["halo_fields"], **report["halo_rhs"]}.items():
        assert err <= 1e-12, (field, err)
    k1, kn = report["halo_grad"]
    assert k1 != 0 and abs(kn - k1) <= 1e-12 * abs(k1)
    assert abs(report["halo_loss"][1] - report["halo_loss"][0]) <= 1e-12 * report["halo_loss"][0]
    assert report["halo_ok"][0] is False and report["halo_ok"][1] < 0
    assert report["halo_ok"][1] == pytest.approx(report["halo_host_shortfall"], rel=1e-12)
    own, halo = 1024 // 4, report["halo_rows"]
    for i, local in enumerate(report["local_rows"]):
        # sorted: the pair sums add in the single-device order
        assert local == sorted(local) and len(local) == own + 2 * halo
        expect = {j % 1024 for j in range(i * own - halo, (i + 1) * own + halo)}
        assert set(local) == expect, i
    assert report["own_rows"]
    assert report["halo_moved"][0] is True and report["halo_moved"][1] > 0
    # the devices' neighbour grids span part of axis 0 only (the equal right-hand sides
    # above were computed on them); rows beyond a grid are reported as a shortfall
    window, cells, n_cells = report["window"]
    assert 0 < window < 1 and cells < n_cells
    assert report["window_narrow"][0] is True and report["window_narrow"][1] > 0
    # what a device receives per evaluation: its two halos of H rows (at least their
    # positions; at most every particle field and the six refreshed ones), not the other
    # devices' states (as the XLA-partitioned layout above does)
    one, four = report["bench_halo"]
    halo = four["halo_rows"]
    assert halo == report["halo_rows"] and one["gathered"] == 0
    row_bytes = four["own_state"] / (1024 // 4)
    assert 2 * halo * 2 * 8 <= four["gathered"] <= 2 * halo * (row_bytes + 6 * 8)


@pytest.mark.slow
def test_sharded_orszag_tang_run_restart_and_conservation(tmp_path):
    """The issue's check: Orszag-Tang 64^2 to t = 0.1 on 4 devices equals the 1-device run to
    <= 1e-12 relative in every field, with the same steps, energy series and momentum; the
    sharded run's file restarts on the devices and reproduces its end."""
    report = _check("devices", tmp_path, 4, 64, 0.1)
    for field, err in report["fields"].items():
        assert err <= 1e-12, (field, err)
    assert report["steps"][0] == report["steps"][1]
    assert report["energy_series"] <= 1e-12
    e1, e4 = report["energy_change"]
    assert abs(e4 - e1) <= 1e-9 * max(e1, 1e-300)
    assert max(report["momentum"]) < 1e-12
    for field, err in report["restart"].items():
        assert err <= 1e-12, (field, err)
    assert io.read(tmp_path / "run4.h5").times[-1] == pytest.approx(0.1)


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def test_two_processes_agree_with_one(tmp_path):
    """A 2-process jax.distributed run (CPU collectives over gloo, one device each) writes one
    file from process 0 whose snapshots equal a single-process run of the same problem."""
    port = _free_port()
    procs = [subprocess.Popen(
        [sys.executable, str(CHECK), "process", str(tmp_path), "16", "0.004"],
        env=_env(1, JAX_COORDINATOR_ADDRESS=f"127.0.0.1:{port}", JAX_NUM_PROCESSES="2",
                 JAX_PROCESS_ID=str(i)),
        stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True) for i in range(2)]
    for proc in procs:
        _, err = proc.communicate(timeout=1800)
        assert proc.returncode == 0, err[-3000:]
    p, c = jspmhd.problems.orszag_tang(resolution=16)
    jspmhd.run(p, c, 0.004, output_every=0.002, out=tmp_path / "single.h5", progress=False,
               log=None)
    multi, single = io.read(tmp_path / "multi.h5"), io.read(tmp_path / "single.h5")
    assert len(multi.snapshots) == len(single.snapshots) == 3
    for a, b in zip(multi.snapshots, single.snapshots):
        for field in ("x", "v", "B", "rho", "h", "u"):
            scale = max(float(np.max(np.abs(b[field]))), 1e-300)
            assert float(np.max(np.abs(a[field] - b[field]))) <= 1e-12 * scale, field
    np.testing.assert_allclose(multi.diagnostics["total_energy"],
                               single.diagnostics["total_energy"], rtol=1e-12)


def _brute_shortfall(x0, devices, halo, length, periodic, radius):
    """The search radius minus the smallest axis-0 distance between a device's particles
    and the particles it does not see, from the index sets themselves."""
    n = x0.shape[0]
    own = n // devices
    worst = -np.inf
    for i in range(devices):
        mine = np.arange(i * own, (i + 1) * own)
        seen = set(mine.tolist())
        seen |= {((i * own - 1 - j) % n) for j in range(halo)}      # the last H before
        seen |= {(((i + 1) * own + j) % n) for j in range(halo)}    # the first H after
        unseen = np.array(sorted(set(range(n)) - seen), dtype=int)
        if unseen.size == 0:
            continue
        d = np.abs(x0[mine][:, None] - x0[unseen][None, :])
        if periodic:
            d = np.minimum(d, length - d)
        worst = max(worst, radius - float(d.min()))
    return worst


@pytest.mark.parametrize("devices,periodic", [(2, True), (3, True), (4, False), (5, True)])
def test_halo_shortfall_is_the_distance_to_the_unseen_particles(devices, periodic):
    """`jspmhd.sharding._shortfall` (the halo check's intervals, as the devices compute it)
    is never below the brute-force shortfall (radius minus the distance between each
    device's particles and those outside its halos) and equals it where the intervals are
    apart, for slab-ordered particles that have drifted, on periodic and open axes; and
    `halo_rows_for` returns the fewest rows (to a multiple of 8) that reach the margin."""
    rng = np.random.default_rng(devices)
    n = 240 * devices
    x = rng.random((n, 2))
    box = jspmhd.Box([0.0, 0.0], [1.0, 1.0], periodic=(periodic, True))
    order = jspmhd.sharding.spatial_order(x, box, 0.05)
    assert sorted(order.tolist()) == list(range(n))
    xs = x[order]
    cells = np.floor(xs[:, 0] / 0.0125).astype(int)  # a quarter of the width along axis 0
    assert np.all(np.diff(cells) >= 0)
    xs[:, 0] += 0.01 * rng.standard_normal(n)   # drifted since the sort
    if periodic:
        xs[:, 0] %= 1.0
    checked = set()
    for halo in (8, 30, 64, 120):
        for radius in (0.02, 0.05):
            fast = jspmhd.sharding._shortfall(xs[:, 0], devices, halo, 1.0, periodic, radius)
            slow = _brute_shortfall(xs[:, 0], devices, halo, 1.0, periodic, radius)
            # never below the truth; equal to it where the intervals are apart
            assert fast >= slow - 1e-12, (halo, radius)
            if fast < radius:
                assert fast == pytest.approx(slow, abs=1e-12), (halo, radius)
                checked.add(halo)
    assert len(checked) >= 2
    h = np.full(n, 0.01)
    rows = jspmhd.sharding.halo_rows_for(xs, h, box, devices, 2.0, margin=1.5)
    reach = 1.5 * 2.0 * 0.01
    assert jspmhd.sharding._shortfall(xs[:, 0], devices, rows, 1.0, periodic, reach) <= 0
    assert rows % 8 == 0 and jspmhd.sharding._shortfall(
        xs[:, 0], devices, rows - 8, 1.0, periodic, reach) > 0


def test_slabs_thinner_than_the_halo_are_refused():
    p, c = jspmhd.problems.orszag_tang(resolution=16)
    c = jspmhd.ensure_neighbours(p, c)
    with pytest.raises(ValueError, match=r"devices: 8 slabs of 32 particles are too thin"):
        jspmhd.sharding.halo_rows_for(p.x, p.h, c.box, 8, c.neighbours.radius_factor)
    one, same, order = jspmhd.sharding.decompose(p, c, 1)  # one device: sorted, as it was
    assert same.decomposition is None
    np.testing.assert_array_equal(np.asarray(one.x), np.asarray(p.x)[order])


@pytest.mark.parametrize("periodic", [True, False])
def test_window_spans_each_devices_rows_and_room_to_drift(periodic):
    """`jspmhd.sharding.window_for`: on a lattice of 40 columns over 4 devices with halos of
    2 columns, the widest device's rows span 10 + 4 columns (on a periodic axis the first
    device's halo from the last is taken as x - L, not across the box), plus a search
    radius at either end."""
    n_col, rows_per_col, dx, radius = 40, 5, 1.0 / 40, 0.03
    x0 = (np.repeat(np.arange(n_col), rows_per_col) + 0.5) * dx
    x = np.stack([x0, np.tile((np.arange(rows_per_col) + 0.5) / rows_per_col, n_col)], -1)
    box = jspmhd.Box([0.0, 0.0], [1.0, 1.0], periodic=(periodic, True))
    window = jspmhd.sharding.window_for(x, box, 4, 2 * rows_per_col, radius)
    widest = (10 + 4 - 1) * dx   # the middle devices' rows (and the first's, if periodic)
    assert window == pytest.approx(widest + 2 * radius, rel=1e-12)
    # a wide halo: the whole box (at most 1)
    assert jspmhd.sharding.window_for(x, box, 4, 20 * rows_per_col, radius) == 1.0

#!/usr/bin/env bash
# One command for a machine with a GPU: the device benchmarks, then the test suite on it.
#
#   pip install -e ".[cuda,test]"      # jax with its CUDA 12 wheels, once
#   bash benchmarks/gpu.sh [OUTDIR]    # writes OUTDIR/devices.json, OUTDIR/tests.log
#                                    (and OUTDIR/sharding.txt on several GPUs)
#
# On a GPU jspmhd runs in float32 unless asked (JSPMHD_FLOAT64=1); the benchmark times both.
set -euo pipefail
cd "$(dirname "$0")/.."
out="${1:-${OUT:-.}}"
mkdir -p "$out"
python - <<'PY'
import jax
print("devices:", jax.devices(), "default backend:", jax.default_backend())
PY
nvidia-smi --query-gpu=name,memory.total,driver_version --format=csv 2>/dev/null || true
# RHS and step times, particle-steps/s and peak memory: 2D 128^2 .. 1024^2, 3D 64^3, 128^3
python benchmarks/bench_devices.py --json "$out/devices.json" | tee "$out/devices.txt"
# the stage breakdown of the Orszag-Tang 128^2 RHS in float32
python benchmarks/bench_rhs.py --dtype float32 --repeats 20 | tee "$out/rhs_float32.txt"
# several GPUs: each device's bytes (shard, halo, temporaries), what it receives per
# evaluation, and one right-hand side on 1, 2, 4, ... of them (the slab decomposition)
n_dev=$(python -c "import jax; print(jax.device_count())")
if [ "$n_dev" -gt 1 ]; then
    counts=1; d=2
    while [ "$d" -le "$n_dev" ]; do counts="$counts,$d"; d=$((d * 2)); done
    python benchmarks/bench_sharding.py --cases 2d:1024,3d:128 --devices "$counts" --time \
        | tee "$out/sharding.txt"
fi
# the default test suite on the GPU
python -m pytest -q -x 2>&1 | tee "$out/tests.log"

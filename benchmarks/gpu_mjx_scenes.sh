#!/usr/bin/env bash
# On a GPU machine: the FR3 contact scenes of DQ-CMP and the energy tanks on mjx, each part under
# its own time limit, outputs flat in OUT (at most 8 files come back).
#   bash benchmarks/gpu_mjx_scenes.sh OUT [parity_limit_s] [ring_limit_s] [fr3_limit_s]
# 1. parity.log: the slow mjx-vs-mujoco tests of the shoe, the bimanual foam and the bearing ring
#    (mjx on the GPU, the C engine on the host; float32 matmuls at full precision);
# 2. ring.log, ring_tables.md, ring_metrics.json: the bearing-ring experiment on mjx with a small
#    operator count (RING_ARGS overrides it), its throughput in ring.log;
# 3. fr3.json / fr3.log: benchmarks/bench_sim.py, FR3 BoxFlip, the C engine's worker processes
#    against mjx at 1024 worlds in the same run.
# A limit of 0 skips its part. XLA compiles are cached in /tmp/jax_cache.
set -u
out=${1:?usage: gpu_mjx_scenes.sh OUT [parity_limit_s] [ring_limit_s] [fr3_limit_s]}
export PYTHONUNBUFFERED=1 JAX_PLATFORMS=cuda,cpu JAX_DEFAULT_MATMUL_PRECISION=highest
export JAX_COMPILATION_CACHE_DIR=${JAX_COMPILATION_CACHE_DIR:-/tmp/jax_cache}
(nvidia-smi -L; nproc; git log --oneline -1; python -c 'import jax, mujoco; print(jax.__version__, mujoco.__version__, jax.devices())') > "$out/device.txt" 2>&1
limit() { [ "$1" != 0 ]; }
if limit "${2:-150}"; then
  timeout "${2:-150}" python -m pytest -p no:cacheprovider -o addopts="" -m slow -q -x -rA \
    tests/test_tasks_shoe.py::test_mjx_matches_mujoco_through_the_first_release \
    tests/test_tasks_foam.py::test_mjx_matches_mujoco_while_bending \
    tests/test_tank_kmp_ring.py::test_mjx_matches_mujoco_grasping_lifting_and_pushed > "$out/parity.log" 2>&1
  echo "rc=$?" >> "$out/parity.log"
fi
if limit "${3:-270}"; then
  rm -rf runs/tank_kmp_ring
  timeout "${3:-270}" python experiments/tank_kmp_ring.py backend=mjx \
    ${RING_ARGS:-eval.operators=64 eval.validation_operators=16} > "$out/ring.log" 2>&1
  echo "rc=$?" >> "$out/ring.log"
  run=$(ls -d runs/tank_kmp_ring/*/ 2>/dev/null | tail -1)
  [ -n "$run" ] && cp "$run"/tables.md "$out/ring_tables.md" 2>/dev/null
  [ -n "$run" ] && cp "$run"/metrics.json "$out/ring_metrics.json" 2>/dev/null
fi
if limit "${4:-120}"; then
  timeout "${4:-120}" python benchmarks/bench_sim.py --threads "$(nproc)" --mujoco-ticks 3000 \
    --scenes fr3_boxflip --batches 1024 --backends mujoco,mjx --parallel process > "$out/fr3.json" 2> "$out/fr3.log"
fi
tail -n 3 "$out"/parity.log "$out"/ring.log 2>/dev/null

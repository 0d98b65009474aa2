#!/usr/bin/env bash
# On a GPU machine: the measurements issue 4 still lacks, each under its own time limit, rows to
# OUT as they finish (stderr logs), JSON summaries at the end of each part.
#   bash benchmarks/gpu_fr3_mjx.sh OUT [limit_default_s] [limit_unfused_s] [limit_depth_s]
# 1. FR3 BoxFlip: the C backend's 16 worker processes first (so a slow mjx compile cannot cut
#    the baseline off), then mjx with XLA's defaults (the GPU's "auto"), same run
#    (fr3.json / fr3.log);
# 2. FR3 BoxFlip on mjx with XLA's fusion passes off (fr3_unfused.*): does DEEP_TREE_OPTIONS pay on
#    the GPU as it does on CPU?
# 3. bench_mjx_depth.py: a depth-4 and a depth-9 hinge chain and both BoxFlip scenes, fused and
#    unfused, 1024 worlds (depth.*).
# Each mjx row's closed_loop_first_call_s is its compile time. XLA compiles are cached in
# /tmp/jax_cache, so a second call on the same warm machine does not recompile finished shapes.
set -u
out=${1:?usage: gpu_fr3_mjx.sh OUT [limit_default_s] [limit_unfused_s] [limit_depth_s]}
export PYTHONUNBUFFERED=1
export JAX_COMPILATION_CACHE_DIR=${JAX_COMPILATION_CACHE_DIR:-/tmp/jax_cache}
(nvidia-smi -L; nproc; git log --oneline -1; python -c 'import jax; print(jax.__version__)') > "$out/device.txt" 2>&1
common="--threads $(nproc) --mujoco-ticks 3000 --scenes fr3_boxflip --batches 1024,4096"
timeout "${2:-240}" python benchmarks/bench_sim.py $common --backends mujoco,mjx --parallel process \
  > "$out/fr3.json" 2> "$out/fr3.log"
timeout "${3:-150}" python benchmarks/bench_sim.py $common --backends mjx \
  --mjx-compiler-options unfused > "$out/fr3_unfused.json" 2> "$out/fr3_unfused.log"
timeout "${4:-150}" python benchmarks/bench_mjx_depth.py --depths 4,9 --batch 1024 --timeout 35 \
  > "$out/depth.json" 2> "$out/depth.log"
grep -h '"scene"\|"case"' "$out"/*.log | cut -c1-300

#!/usr/bin/env bash
# On a GPU machine: the measurements issue 4 still lacks, each under its own time limit, rows to
# OUT as they finish (stderr logs), JSON summaries at the end of each part.
#   bash benchmarks/gpu_fr3_mjx.sh OUT [limit1_s] [limit2_s] [limit3_s] [limit4_s]
# 1. FR3 BoxFlip: the C backend's worker processes (one per core) first, so a slow mjx compile
#    cannot cut the baseline off, then mjx with its defaults (level barriers on for this depth-9
#    tree), 1024 and 4096 worlds (FR3_BATCHES=1024 keeps one), same run (fr3.json / fr3.log);
# 2. FR3 BoxFlip on mjx without barriers, XLA's defaults, 1024 worlds (fr3_fused.*);
# 3. the same with XLA's fusion passes off, DEEP_TREE_OPTIONS (fr3_unfused.*);
# 4. bench_mjx_depth.py: one FR3 BoxFlip mjx.step in all four modes (default, no_fusion, barriers,
#    barriers_no_fusion), 1024 worlds (depth.*).
# A limit of 0 skips its part.
# Each mjx row's closed_loop_first_call_s is its compile time. XLA compiles are cached in
# /tmp/jax_cache, so a second call on the same warm machine does not recompile finished shapes.
set -u
out=${1:?usage: gpu_fr3_mjx.sh OUT [limit1_s] [limit2_s] [limit3_s] [limit4_s]}
export PYTHONUNBUFFERED=1
export JAX_COMPILATION_CACHE_DIR=${JAX_COMPILATION_CACHE_DIR:-/tmp/jax_cache}
(nvidia-smi -L; nproc; git log --oneline -1; python -c 'import jax; print(jax.__version__)') > "$out/device.txt" 2>&1
part() {  # part LIMIT_S NAME ARGS...: bench ARGS under timeout, stdout to NAME.json, stderr NAME.log
  local limit=$1 name=$2; shift 2
  [ "$limit" = 0 ] && return
  timeout "$limit" python "$@" > "$out/$name.json" 2> "$out/$name.log"
}
common="--threads $(nproc) --mujoco-ticks 3000 --scenes fr3_boxflip"
part "${2:-240}" fr3 benchmarks/bench_sim.py $common --batches "${FR3_BATCHES:-1024,4096}" \
  --backends mujoco,mjx --parallel process
part "${3:-120}" fr3_fused benchmarks/bench_sim.py $common --batches 1024 --backends mjx \
  --mjx-level-barriers off
part "${4:-120}" fr3_unfused benchmarks/bench_sim.py $common --batches 1024 --backends mjx \
  --mjx-level-barriers off --mjx-compiler-options unfused
part "${5:-150}" depth benchmarks/bench_mjx_depth.py --depths "" --scenes boxflip_fr3 --batch 1024 \
  --timeout 40
grep -h '"scene"\|"case"' "$out"/*.log | cut -c1-300

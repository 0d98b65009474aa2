#!/usr/bin/env bash
# On a GPU machine: one GIPD task on a preset for every (data seed, training seed) pair, each pair
# its own process side by side (C mujoco engine, one host core each; networks on the GPU), then
# the pooled table (experiments/gipd_pool.py) into OUT.
#   [RESUME=1] [PRESET=default] [ARGS="key=value ..."] \
#     bash benchmarks/gpu_gipd_seeds.sh TASK OUT "DATA_SEEDS" "TRAIN_SEEDS" [limit_s]
# e.g. bash benchmarks/gpu_gipd_seeds.sh boxflip $OUT "0 1" "0 1 2 3 4 5" 540
# Run folders: /tmp/cmpjax_seeds/<task>/d<seed>_t<train_seed>; RESUME=1 continues them (machine
# still warm). OUT gets pool.md, pool.json, one log per run and each run's tables.md.
set -u
task=${1:?usage: gpu_gipd_seeds.sh TASK OUT "DATA_SEEDS" "TRAIN_SEEDS" [limit_s]}
out=${2:?OUT}
dseeds=${3:-"0 1"}
tseeds=${4:-"0 1 2"}
export PYTHONUNBUFFERED=1
export JAX_COMPILATION_CACHE_DIR=${JAX_COMPILATION_CACHE_DIR:-/tmp/jax_cache}
export JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS=${JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS:-2}
export XLA_PYTHON_CLIENT_PREALLOCATE=false
root=/tmp/cmpjax_seeds/$task
mkdir -p "$root" "$out"
nvidia-smi -L >> "$out/seeds.log" 2>&1
t0=$(date +%s)
dirs=()
for d in $dseeds; do
  for t in $tseeds; do
    o=$root/d${d}_t${t}
    if [ -n "${RESUME:-}" ] && [ -d "$o/gipd_$task" ]; then how="--resume latest"; else how=""; fi
    timeout "${5:-540}" python experiments/gipd_$task.py --config "${PRESET:-default}" --out "$o" $how \
      seed=$d train_seed=$t backend=mujoco n_threads=1 eval.clips=false ${ARGS:-} >> "$out/run_d${d}_t${t}.log" 2>&1 &
    dirs+=("$o")
  done
done
wait
echo "[gpu_gipd_seeds] runs done, wall=$(( $(date +%s) - t0 )) s" >> "$out/seeds.log"
fin=()
for o in "${dirs[@]}"; do
  r=$(ls -d "$o"/gipd_$task/* 2>/dev/null | tail -1)
  if [ -n "$r" ] && [ -f "$r/metrics.json" ]; then fin+=("$r"); cp "$r/tables.md" "$out/tables_$(basename "$o").md"; fi
done
echo "[gpu_gipd_seeds] ${#fin[@]} of ${#dirs[@]} runs finished" >> "$out/seeds.log"
[ ${#fin[@]} -gt 0 ] && python experiments/gipd_pool.py "${fin[@]}" --out "$out" >> "$out/seeds.log" 2>&1
exit 0

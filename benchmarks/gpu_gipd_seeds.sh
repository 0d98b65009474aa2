#!/usr/bin/env bash
# On a GPU machine: one GIPD task on a preset for every (data seed, training seed) pair, each pair
# its own process side by side (C mujoco engine, one host core each; networks on the GPU), then
# the pooled table (experiments/gipd_pool.py) into OUT.
#   [RESUME=1] [PRESET=default] [ARGS="key=value ..."] \
#     bash benchmarks/gpu_gipd_seeds.sh TASK OUT "DATA_SEEDS" "TRAIN_SEEDS" [limit_s]
# e.g. bash benchmarks/gpu_gipd_seeds.sh boxflip $OUT "0 1" "0 1 2 3 4 5" 540
# Run folders: /tmp/cmpjax_seeds/<task>/d<seed>_t<train_seed>; the training seeds after the first
# of a data seed reuse its data stages (--reuse-data); RESUME=1 continues the runs (machine still
# warm). OUT gets pool.md, pool.json, one log per run and each run's tables.md.
# LANES=data (a small CPU): one process per data seed at a time, its training seeds one after
# another, instead of every pair side by side; limit_s is then per run.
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
limit=${5:-540}
# The first training seed of a data seed makes its data stages; the others wait for them (the
# line of stage 5 in its log) and start from them (--reuse-data), within the same time limit.
data_run() {  # data_run LOG: the run folder once its data stages are done, "" at the limit
  local waited=0
  while ! grep -q '^\[stage 5/' "$1" 2>/dev/null; do
    sleep 5; waited=$((waited + 5)); [ $waited -ge "$limit" ] && return 0
  done
  sed -n 's/^\[gipd_[a-z0-9_]*\] preset=[^ ]* run=//p' "$1" | head -1
}
run() {  # run DATA_SEED TRAIN_SEED FIRST_TRAIN_SEED
  local d=$1 t=$2 o=$root/d$1_t$2 how="" t0=$(date +%s)
  if [ -n "${RESUME:-}" ] && [ -d "$o/gipd_$task" ]; then how="--resume latest"
  elif [ "$t" != "$3" ]; then
    src=$(data_run "$out/run_d${d}_t$3.log")
    [ -z "$src" ] && { echo "no data run of d${d}_t$3 within ${limit} s" >> "$out/run_d${d}_t${t}.log"; return; }
    how="--reuse-data $src"
  fi
  local left=$((limit - ($(date +%s) - t0)))
  [ $left -lt 30 ] && { echo "only ${left} s left after waiting for the data stages" >> "$out/run_d${d}_t${t}.log"; return; }
  timeout $left python experiments/gipd_$task.py --config "${PRESET:-default}" --out "$o" $how \
    seed=$d train_seed=$t backend=mujoco n_threads=1 eval.clips=false ${ARGS:-} >> "$out/run_d${d}_t${t}.log" 2>&1
}
dirs=()
first=${tseeds%% *}
for d in $dseeds; do
  for t in $tseeds; do dirs+=("$root/d${d}_t${t}"); done
  if [ "${LANES:-}" = data ]; then
    ( for t in $tseeds; do run "$d" "$t" "$first"; done ) &
  else
    for t in $tseeds; do run "$d" "$t" "$first" & done
  fi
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

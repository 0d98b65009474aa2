#!/usr/bin/env bash
# On a GPU machine: the GIPD full preset on BoxFlip (optionally followed by the default sweep of that
# run on the mjx backend); outputs copied flat into OUT (at most 8 files).
#   [RESUME=1] [RESTORE=run.tgz] [ARGS="key=value ... | --reuse-data DIR ..."] [SWEEP=1 SWEEP_ARGS="methods=[gipd]"] \
#     bash benchmarks/gpu_gipd_full.sh OUT [pipeline_limit_s] [sweep_limit_s]
# The run folder lives in /tmp/cmpjax_runs. RESUME=1 continues the latest run there (while the
# machine stays warm). After every call OUT/run.tgz packs the latest run without its checkpoints,
# policies and evaluation logs (those of the full preset are ~16-70 MB each and do not come back):
# the finished data stages (demos, labels, curriculum, timing), logs, stages.json and results.
# RESTORE=<such a run.tgz> unpacks it first on a fresh machine; then ARGS="--reuse-data
# /tmp/cmpjax_runs/gipd_boxflip/<ts>" trains and evaluates on those data stages.
# XLA compiles are cached in /tmp/jax_cache, so a resumed call does not recompile finished shapes.
set -u
out=${1:?usage: gpu_gipd_full.sh OUT [pipeline_limit_s] [sweep_limit_s]}
export PYTHONUNBUFFERED=1
export JAX_COMPILATION_CACHE_DIR=${JAX_COMPILATION_CACHE_DIR:-/tmp/jax_cache}
export JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS=${JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS:-2}
runs=/tmp/cmpjax_runs
mkdir -p $runs
if [ -n "${RESTORE:-}" ] && [ ! -d $runs/gipd_boxflip ]; then
  tar xzf "$RESTORE" -C $runs && echo "[gpu_gipd_full] restored $RESTORE" >> "$out/gipd_full.log"
fi
nvidia-smi -L >> "$out/gipd_full.log" 2>&1
t0=$(date +%s)
timeout "${2:-420}" python experiments/gipd_boxflip.py --config full --out $runs ${RESUME:+--resume latest} ${ARGS:-} >> "$out/gipd_full.log" 2>&1
echo "[gpu_gipd_full] pipeline rc=$? wall=$(( $(date +%s) - t0 )) s" >> "$out/gipd_full.log"
run=$(ls -d $runs/gipd_boxflip/* | tail -1)
cp "$run/tables.md" "$run/metrics.json" "$run/fig4_gipd_rollout.png" "$out/" 2>/dev/null
if [ -f "$run/metrics.json" ] && [ -n "${SWEEP:-}" ]; then
  t0=$(date +%s)
  timeout "${3:-120}" python experiments/sweep.py --out $runs backend=mjx ${SWEEP_ARGS:-} > "$out/sweep_mjx.log" 2>&1
  echo "[gpu_gipd_full] sweep rc=$? wall=$(( $(date +%s) - t0 )) s" >> "$out/sweep_mjx.log"
  sw=$(ls -d "$run"/sweeps/* 2>/dev/null | tail -1)
  [ -n "$sw" ] && cp "$sw/sweep.json" "$sw/sweep.png" "$out/" 2>/dev/null
fi
tar czf "$out/run.tgz" --exclude='eval_*.npz' --exclude='ckpt_*' --exclude='policy_*' -C $runs "gipd_boxflip/$(basename "$run")"

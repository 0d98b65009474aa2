#!/usr/bin/env bash
# On a GPU machine: the GIPD full preset on BoxFlip, then the default sweep of that run on the mjx
# backend (sharded over every local GPU); outputs copied flat into OUT (at most 8 files).
#   [RESUME=1] [SWEEP_ARGS="methods=[gipd]"] bash benchmarks/gpu_gipd_full.sh OUT [pipeline_limit_s] [sweep_limit_s]
set -u
out=${1:?usage: gpu_gipd_full.sh OUT [pipeline_limit_s] [sweep_limit_s]}
export PYTHONUNBUFFERED=1
runs=/tmp/cmpjax_runs
nvidia-smi -L > "$out/gipd_full.log" 2>&1
t0=$(date +%s)
timeout "${2:-420}" python experiments/gipd_boxflip.py --config full --out $runs ${RESUME:+--resume} >> "$out/gipd_full.log" 2>&1
echo "[gpu_gipd_full] pipeline rc=$? wall=$(( $(date +%s) - t0 )) s" >> "$out/gipd_full.log"
run=$(ls -d $runs/gipd_boxflip/* | tail -1)
cp "$run/tables.md" "$run/metrics.json" "$run/fig4_gipd_rollout.png" "$out/" 2>/dev/null
if [ -f "$run/metrics.json" ]; then
  t0=$(date +%s)
  timeout "${3:-120}" python experiments/sweep.py --out $runs backend=mjx ${SWEEP_ARGS:-} > "$out/sweep_mjx.log" 2>&1
  echo "[gpu_gipd_full] sweep rc=$? wall=$(( $(date +%s) - t0 )) s" >> "$out/sweep_mjx.log"
  sw=$(ls -d "$run"/sweeps/* 2>/dev/null | tail -1)
  [ -n "$sw" ] && cp "$sw/sweep.json" "$sw/sweep.png" "$out/" 2>/dev/null
fi
tar czf "$out/run.tgz" --exclude='ckpt_*' --exclude='eval_*.npz' -C $runs gipd_boxflip

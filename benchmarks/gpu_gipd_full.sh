#!/usr/bin/env bash
# On a GPU machine: the GIPD full preset on BoxFlip (optionally followed by the default sweep of that
# run on the mjx backend); outputs copied flat into OUT (at most 8 files).
#   [RESUME=1] [RESTORE=run.tgz] [ARGS="key=value ... | --reuse-data DIR ..."] [PARALLEL=1] \
#     [SWEEP=1 SWEEP_ARGS="methods=[gipd]"] bash benchmarks/gpu_gipd_full.sh OUT [pipeline_limit_s] [sweep_limit_s]
# The run folders live in /tmp/cmpjax_runs. RESUME=1 continues the latest run there (while the
# machine stays warm). After every call OUT/run.tgz packs the latest run without its checkpoints,
# policies and evaluation logs (those of the full preset are ~16-70 MB each and do not come back):
# the finished data stages (demos, labels, curriculum, timing), logs, stages.json and results.
# RESTORE=<such a run.tgz> unpacks it first on a fresh machine; then ARGS="--reuse-data
# /tmp/cmpjax_runs/gipd_boxflip/<ts>" trains and evaluates on those data stages.
# PARALLEL=1 (needs --reuse-data in ARGS, or RESUME=1 of such a call) trains and evaluates each
# method as its own process (eval.methods=[m], run under /tmp/cmpjax_runs/<m>, a third of the GPU
# memory each), side by side on the one GPU, then experiments/gipd_merge.py writes the comparison
# report (the numbers equal those of one all-methods run: see cmpjax/methods/gipd/merge.py).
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
# A resumed run keeps its saved config (ARGS' overrides included): no --config then.
if [ -n "${RESUME:-}" ]; then how="--resume latest"; else how="--config full ${ARGS:-}"; fi
t0=$(date +%s)
if [ -n "${PARALLEL:-}" ]; then
  for m in gipd acp dp; do
    XLA_PYTHON_CLIENT_MEM_FRACTION=0.3 timeout "${2:-420}" python experiments/gipd_boxflip.py \
      --out $runs/$m $how "eval.methods=[$m]" >> "$out/gipd_full_$m.log" 2>&1 &
  done
  wait
  echo "[gpu_gipd_full] parallel pipelines done, wall=$(( $(date +%s) - t0 )) s" >> "$out/gipd_full.log"
  mine=$(for m in gipd acp dp; do ls -d $runs/$m/gipd_boxflip/* | tail -1; done)
  run=$runs/merged/gipd_boxflip/$(date +%Y%m%d-%H%M%S)
  python experiments/gipd_merge.py $mine --out $run >> "$out/gipd_full.log" 2>&1
  echo "[gpu_gipd_full] merge rc=$? wall=$(( $(date +%s) - t0 )) s" >> "$out/gipd_full.log"
  pack=$(for d in $mine $run; do echo "${d#$runs/}"; done)
else
  timeout "${2:-420}" python experiments/gipd_boxflip.py --out $runs $how >> "$out/gipd_full.log" 2>&1
  echo "[gpu_gipd_full] pipeline rc=$? wall=$(( $(date +%s) - t0 )) s" >> "$out/gipd_full.log"
  run=$(ls -d $runs/gipd_boxflip/* | tail -1)
  pack="gipd_boxflip/$(basename "$run")"
fi
cp "$run/tables.md" "$run/metrics.json" "$run/fig4_gipd_rollout.png" "$out/" 2>/dev/null
if [ -n "${SWEEP:-}" ] && [ -n "${PARALLEL:-}" ]; then
  echo "[gpu_gipd_full] SWEEP skipped: the merged report holds no policies (sweep a per-method run)" >> "$out/gipd_full.log"
elif [ -f "$run/metrics.json" ] && [ -n "${SWEEP:-}" ]; then
  t0=$(date +%s)
  timeout "${3:-120}" python experiments/sweep.py --out $runs backend=mjx ${SWEEP_ARGS:-} > "$out/sweep_mjx.log" 2>&1
  echo "[gpu_gipd_full] sweep rc=$? wall=$(( $(date +%s) - t0 )) s" >> "$out/sweep_mjx.log"
  sw=$(ls -d "$run"/sweeps/* 2>/dev/null | tail -1)
  [ -n "$sw" ] && cp "$sw/sweep.json" "$sw/sweep.png" "$out/" 2>/dev/null
fi
tar czf "$out/run.tgz" --exclude='eval_*.npz' --exclude='ckpt_*' --exclude='policy_*' -C $runs $pack

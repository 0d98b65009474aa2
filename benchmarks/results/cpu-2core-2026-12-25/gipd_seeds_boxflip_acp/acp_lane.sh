#!/usr/bin/env bash
# ACP-only runs with the fixed normaliser: the BoxFlip grid's 12 (data, training) seed pairs on the
# grid's data stages, then the documented MCB / LEGO seeds.
cd /tmp/acpfix
. /work/main/.venv/bin/activate
export PYTHONPATH=/tmp/acpfix PYTHONUNBUFFERED=1 JAX_COMPILATION_CACHE_DIR=/tmp/jax_cache JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS=2
mkdir -p /tmp/acp2
common="eval.clips=false n_threads=1 eval.methods=[acp]"
latest() { ls -d $1/gipd_*/* | tail -1; }
for t in 0 1 2 3 4 5; do for d in 0 1; do
  python experiments/gipd_boxflip.py --out /tmp/acp2/boxflip_d${d}_t$t --reuse-data "$(latest /tmp/cmpjax_seeds/boxflip/d${d}_t0)" \
    seed=$d train_seed=$t eval.nominal_trials=50 eval.challenging_trials=20 $common > /tmp/acp2/boxflip_d${d}_t$t.log 2>&1
  echo "boxflip d${d}_t$t rc=$?" >> /tmp/acp2/lane.log
done; done
one() {  # one TASK NAME [args...]
  local task=$1 name=$2; shift 2
  python experiments/gipd_$task.py --out /tmp/acp2/${task}_$name "$@" $common > /tmp/acp2/${task}_$name.log 2>&1
  echo "$task $name rc=$?" >> /tmp/acp2/lane.log
}
one mcb d0t0 seed=0 train_seed=0
one mcb d0t1 --reuse-data "$(latest /tmp/acp2/mcb_d0t0)" seed=0 train_seed=1
one mcb d1t1 seed=1 train_seed=1
one lego d0t0 seed=0 train_seed=0
one lego d0t1 --reuse-data "$(latest /tmp/acp2/lego_d0t0)" seed=0 train_seed=1
echo done >> /tmp/acp2/lane.log

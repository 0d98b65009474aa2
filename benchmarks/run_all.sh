#!/usr/bin/env bash
# Run every benchmark with its own time limit; each writes <out>/<name>.json (stdout) and .log (stderr).
#   bash benchmarks/run_all.sh OUT_DIR [quick]
# A benchmark that runs past its limit leaves its log (and no JSON); the others still run.
# ONLY="primitives sim" runs a subset; LIMIT_<name>=S overrides a time limit; SIM_ARGS, PRIM_ARGS,
# ASM_ARGS pass options to bench_sim.py (e.g. --batches 1,4096), bench_primitives.py, bench_assembly_blocks.py.
set -u
out=${1:?usage: run_all.sh OUT_DIR [quick]}
mode=${2:-full}
mkdir -p "$out"
cd "$(dirname "$0")"
q=""; [ "$mode" = quick ] && q="--quick"
run() {  # name limit_s args...
  local name=$1 limit=$2; shift 2
  local var="LIMIT_$name"; limit=${!var:-$limit}
  if [ -n "${ONLY:-}" ] && [[ " $ONLY " != *" $name "* ]]; then return; fi
  local t0=$(date +%s)
  timeout "$limit" python "$@" >"$out/$name.json" 2>"$out/$name.log"
  local rc=$?
  echo "{\"benchmark\": \"$name\", \"rc\": $rc, \"wall_s\": $(( $(date +%s) - t0 ))}" | tee -a "$out/summary.jsonl"
}
run primitives 150 bench_primitives.py $q ${PRIM_ARGS:-}
run blocks 120 bench_blocks.py $q
run assembly_ddvfa 150 bench_assembly_blocks.py $q --sections ddvfa ${ASM_ARGS:-}
run assembly_gmm_ampc 150 bench_assembly_blocks.py $q --sections gmm,ampc --baseline-max 100000 ${ASM_ARGS:-}
run gipd_policy 120 bench_gipd_policy.py $q
run sim 240 bench_sim.py $q ${SIM_ARGS:-}

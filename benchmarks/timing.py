"""Timing helpers shared by the benchmark scripts (run as ``python benchmarks/<name>.py``)."""
import json
import os
import subprocess
import sys
import time

import jax
import numpy as np


def best_time(fn, reps: int) -> float:
    """Best-of-``reps`` wall time of ``fn()`` in seconds (results blocked), after one warm-up call;
    the minimum is the time least disturbed by other processes on a shared machine."""
    jax.block_until_ready(fn())
    ts = []
    for _ in range(reps):
        t0 = time.perf_counter()
        jax.block_until_ready(fn())
        ts.append(time.perf_counter() - t0)
    return float(np.min(ts))


def run_in_fresh_process(args: list, timeout: float, **ident) -> dict:
    """Run ``python <args>`` in a new process (nothing compiled or cached carries over) and return
    the last JSON line it prints on stdout; on failure or after ``timeout`` seconds, ``ident`` with
    an ``error``. The row is also printed on stderr, as progress that survives a time limit."""
    try:
        p = subprocess.run([sys.executable, *args], capture_output=True, text=True, timeout=timeout, env=os.environ)
        lines = [ln for ln in p.stdout.splitlines() if ln.startswith("{")]
        row = json.loads(lines[-1]) if lines else dict(ident, error=p.stderr.strip().splitlines()[-1:])
    except subprocess.TimeoutExpired:
        row = dict(ident, error=f"timeout {timeout} s")
    print(json.dumps(row), file=sys.stderr, flush=True)
    return row

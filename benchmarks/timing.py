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


def peer_threads(fn, kind: str = "blas", reps: int = 1) -> dict:
    """Time a peer library's ``fn()`` (best of ``reps`` calls after a warm-up when ``reps > 1``, wall
    seconds) at one thread and at its default
    thread count, and keep the faster: on a busy 2-core machine a 2-thread OpenMP/BLAS pool can be
    10-30x slower than one thread, so a peer is only fairly represented by its better setting.

    ``kind``: ``"blas"`` limits NumPy/SciPy/scikit-learn's BLAS and OpenMP pools with threadpoolctl;
    ``"torch"`` uses ``torch.set_num_threads`` (restored afterwards). Returns ``s`` (the faster),
    ``threads`` (which), ``s_1thread``, ``s_default``, ``default_threads``.
    """
    def timed():
        ts = []
        for _ in range(reps + (reps > 1)):
            t0 = time.perf_counter()
            fn()
            ts.append(time.perf_counter() - t0)
        return float(np.min(ts[1:] if reps > 1 else ts))

    if kind == "torch":
        import torch
        n0 = torch.get_num_threads()
        s_def = timed()
        torch.set_num_threads(1)
        try:
            s_one = timed()
        finally:
            torch.set_num_threads(n0)
    else:
        from threadpoolctl import threadpool_info, threadpool_limits
        n0 = max([p.get("num_threads", 1) for p in threadpool_info()] or [1])
        s_def = timed()
        with threadpool_limits(limits=1):
            s_one = timed()
    best_one = s_one <= s_def
    return dict(s=min(s_one, s_def), threads=1 if best_one else n0, s_1thread=s_one, s_default=s_def,
                default_threads=n0)

"""Full float32 matmul precision for geometric decoding and fitting.

On NVIDIA GPUs XLA runs float32 matmuls with TF32 passes by default (10-bit mantissa). Measured
on an H100 (``benchmarks/bench_primitives.py``, float32 JAX vs float64 NumPy): the GIP decode's
states then differed from the float64 reference by up to 24 % (relative); with full precision by
3e-4, at 0.9-1.0x the throughput. Pose, stiffness and direction references go to a controller, so
the primitives pin full precision; networks keep the backend default. CPU results are unchanged.
"""
from __future__ import annotations

import functools

import jax


def full_precision(fn):
    """Decorator: trace ``fn`` under ``jax.default_matmul_precision("highest")``."""

    @functools.wraps(fn)
    def wrapped(*args, **kwargs):
        with jax.default_matmul_precision("highest"):
            return fn(*args, **kwargs)

    return wrapped

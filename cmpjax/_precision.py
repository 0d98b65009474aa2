"""Full float32 matmul precision for geometric decoding and fitting.

On NVIDIA GPUs XLA runs float32 matmuls with TF32 passes by default (10-bit mantissa): the GIP
decode and the dual-quaternion GP then differ from their float64 references far beyond float32
round-off, with full precision at nearly the same speed (docs/results/benchmarks.md). Pose,
stiffness, direction and wrench references go to a controller, so the primitives and the GP pin
full precision; networks keep the backend default. CPU results are unchanged.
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


def matmul_precisions(fn, *args) -> list:
    """The ``precision`` of every ``dot_general`` that tracing ``fn(*args)`` produces, nested
    jaxprs (``custom_jvp``, ``scan``, ``cond``, ``pjit``) included: an audit of what a function
    really runs at."""
    def walk(jaxpr):
        out = []
        for eqn in jaxpr.eqns:
            if eqn.primitive.name == "dot_general":
                out.append(eqn.params["precision"])
            for v in eqn.params.values():
                for sub in (v if isinstance(v, (list, tuple)) else [v]):
                    inner = getattr(sub, "jaxpr", sub)
                    if hasattr(inner, "eqns"):
                        out.extend(walk(inner))
        return out

    return walk(jax.make_jaxpr(fn)(*args).jaxpr)

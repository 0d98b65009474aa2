"""The compiled programs a stage (or a test module) leaves behind are released: their memory
mappings, which exhausted ``vm.max_map_count`` in long runs, go back (cmpjax.io.compile_cache)."""
import jax
import jax.numpy as jnp
import pytest

from cmpjax.harness.stages import StageRunner
from cmpjax.io import compile_cache


def _compile_many(n=40, first=4):
    """``n`` distinct programs (each shape its own compile), kept alive by JAX's caches."""
    def body(x):
        for i in range(20):             # unrolled: a program of some size
            x = jnp.tanh(x @ (x.T @ x) * (i + 1) + x) + jnp.cumsum(x, axis=i % 2)
        return x
    f = jax.jit(body)
    for k in range(first, first + n):
        f(jnp.ones((k, 3))).block_until_ready()


def test_a_stage_releases_the_mappings_its_programs_held(tmp_path, monkeypatch):
    """Past the threshold (here 0: always) a finished stage gives its programs' mappings back."""
    if compile_cache.map_count() is None:
        pytest.skip("no /proc/self/maps on this platform")
    monkeypatch.setattr(compile_cache, "RELEASE_FRACTION", 0.0)
    _compile_many(8, first=100)         # the compiler's own one-time mappings (threads, arenas)
    compile_cache.release()
    before = compile_cache.map_count()
    grown = {}

    def stage():
        _compile_many()
        grown["maps"] = compile_cache.map_count()
        return {}

    StageRunner(str(tmp_path), log=lambda s: None, plan=["compile"]).run("compile", stage)
    after = compile_cache.map_count()
    assert grown["maps"] - before > 100, (before, grown)       # the programs held mappings ...
    assert after - before < 0.3 * (grown["maps"] - before), (before, grown, after)   # ... given back


def test_below_the_threshold_a_stage_keeps_its_programs(tmp_path):
    """A process far from ``vm.max_map_count`` keeps its compiled programs between stages (a small
    run does not reload them from disk), and the threshold is read against the kernel's limit."""
    if compile_cache.map_count() is None:
        pytest.skip("no /proc/self/maps on this platform")
    assert compile_cache.max_map_count() > 1000
    n = compile_cache.map_count()
    assert not compile_cache.release_if_crowded(fraction=2 * n / compile_cache.max_map_count())
    assert compile_cache.release_if_crowded(fraction=0.5 * n / compile_cache.max_map_count())
    f = jax.jit(lambda x: jnp.sin(x) * 2)

    def stage():
        f(jnp.ones(3)).block_until_ready()
        return {}

    StageRunner(str(tmp_path), log=lambda s: None, plan=["a"]).run("a", stage)
    assert f._cache_size() == 1        # still compiled: a later stage calls it without a recompile

"""The experiments' persistent compilation cache: a second process loads what the first compiled,
``CMPJAX_COMPILATION_CACHE=0`` turns it off, and a user's own ``JAX_COMPILATION_CACHE_DIR`` wins."""
import json
import os
import subprocess
import sys

import pytest

from cmpjax.io import compile_cache

# One process: enable the cache, compile a fresh function, report the cache's hit/miss events.
PROBE = """
import json, jax, jax.numpy as jnp
from cmpjax.io import compile_cache
events = []
jax.monitoring.register_event_listener(lambda name, **kw: events.append(name))
path = compile_cache.enable(min_compile_s=0.0)
y = jax.jit(lambda x: jnp.sin(x) * 3.0 + jnp.cumsum(x))(jnp.arange(5.0))
print(json.dumps({"path": path, "y0": float(y[0]),
                  "hits": events.count("/jax/compilation_cache/cache_hits"),
                  "misses": events.count("/jax/compilation_cache/cache_misses")}))
"""


def _probe(**env):
    env = {k: v for k, v in {**os.environ, **env}.items() if v is not None}
    out = subprocess.run([sys.executable, "-c", PROBE], env=env, capture_output=True, text=True, check=True)
    return json.loads(out.stdout.strip().splitlines()[-1])


def test_second_process_loads_what_the_first_compiled(tmp_path):
    cache = tmp_path / "cache"
    first = _probe(CMPJAX_COMPILATION_CACHE=str(cache), JAX_COMPILATION_CACHE_DIR=None)
    assert first["path"] == str(cache) and first["misses"] >= 1 and first["hits"] == 0
    assert any(cache.iterdir())
    second = _probe(CMPJAX_COMPILATION_CACHE=str(cache), JAX_COMPILATION_CACHE_DIR=None)
    assert second["hits"] >= 1 and second["misses"] == 0 and second["y0"] == first["y0"] == 0.0


def test_off_switch_and_the_users_jax_setting(tmp_path):
    off = _probe(CMPJAX_COMPILATION_CACHE="0", JAX_COMPILATION_CACHE_DIR=None)
    assert off["path"] is None and off["hits"] == off["misses"] == 0
    mine = tmp_path / "mine"
    kept = _probe(CMPJAX_COMPILATION_CACHE=str(tmp_path / "ours"), JAX_COMPILATION_CACHE_DIR=str(mine))
    assert kept["path"] == str(mine) and not (tmp_path / "ours").exists()   # JAX's own thresholds apply there


def test_prune_deletes_the_oldest_entries_down_to_the_kept_fraction(tmp_path):
    for i in range(10):                       # 10 entries of 100 bytes, entry_0 the oldest
        f = tmp_path / f"entry_{i}"
        f.write_bytes(b"x" * 100)
        os.utime(f, ns=(1_000_000_000 * (i + 1),) * 2)
    assert compile_cache.prune(tmp_path, max_bytes=1000) == 0           # at the bound: nothing goes
    assert compile_cache.prune(tmp_path, max_bytes=500) == 6            # down to 0.8 * 500 bytes
    assert sorted(p.name for p in tmp_path.iterdir()) == [f"entry_{i}" for i in range(6, 10)]


def test_a_directory_that_cannot_be_made_turns_the_cache_off_with_a_warning(tmp_path):
    (tmp_path / "file").write_text("not a directory")
    with pytest.warns(UserWarning, match="compilation cache off.*file/jax"):
        assert compile_cache.enable(tmp_path / "file" / "jax") is None

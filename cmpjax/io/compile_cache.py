"""JAX's persistent compilation cache for the experiment entry points.

Most of a small run's wall time is XLA compiling the same rollout, training and sampling functions
again in every process. With the cache on, a rerun, a ``--resume``, a ``--reuse-data`` retrain or
a sweep loads them from disk: the tiny GIPD BoxFlip configuration of the test suite took 247 s
cold and 89 s warm on a 2-core CPU (same config, back to back; 1116 entries, 14 MB).

Where: ``$CMPJAX_COMPILATION_CACHE`` if it is a path, else ``$XDG_CACHE_HOME/cmpjax/jax``
(``~/.cache/cmpjax/jax``). ``CMPJAX_COMPILATION_CACHE=0`` (or ``off``) turns it off. A cache
directory the user gave JAX itself (``JAX_COMPILATION_CACHE_DIR``) is left as it is.

The size bound is kept here, once per :func:`enable`, by deleting the least recently written
entries (:func:`prune`), not by JAX: JAX's own bound rescans the whole directory under a file lock
at every write, which cost more than it saved with a thousand small entries. JAX writes an entry in
place, so two processes compiling the same program at once may make one of them warn about an
unreadable entry and compile it itself. Keep the cache private: JAX treats its entries
as trusted code.
"""
from __future__ import annotations

import os
import warnings

ENV = "CMPJAX_COMPILATION_CACHE"
MAX_BYTES = 2 << 30     # 2 GiB
MIN_COMPILE_S = 0.02    # cache programs that took longer than this to compile [s]
OFF = ("0", "off", "false", "no")


def default_dir() -> str:
    """``$XDG_CACHE_HOME/cmpjax/jax``, ``~/.cache/cmpjax/jax`` without it."""
    root = os.environ.get("XDG_CACHE_HOME") or os.path.join(os.path.expanduser("~"), ".cache")
    return os.path.join(root, "cmpjax", "jax")


def prune(path: str | os.PathLike, max_bytes: int, keep_fraction: float = 0.8) -> int:
    """Delete the oldest (by modification time) files in ``path`` until the total is at most
    ``keep_fraction * max_bytes`` when it exceeds ``max_bytes``; returns how many were deleted."""
    entries = []
    with os.scandir(path) as it:
        for e in it:
            if e.is_file(follow_symlinks=False):
                st = e.stat(follow_symlinks=False)
                entries.append((st.st_mtime_ns, st.st_size, e.path))
    total = sum(size for _, size, _ in entries)
    if total <= max_bytes:
        return 0
    deleted = 0
    for _, size, file in sorted(entries):
        if total <= keep_fraction * max_bytes:
            break
        try:
            os.unlink(file)
        except FileNotFoundError:     # another process pruned it first
            pass
        total -= size
        deleted += 1
    return deleted


def enable(path: str | os.PathLike | None = None, max_bytes: int = MAX_BYTES,
           min_compile_s: float = MIN_COMPILE_S) -> str | None:
    """Turn the persistent compilation cache on; returns its directory, or None when it is off
    (also, with a warning, when the directory cannot be created).

    Args:
      path: cache directory; default ``$CMPJAX_COMPILATION_CACHE`` or :func:`default_dir`.
      max_bytes: size bound of the cache [bytes], applied now by :func:`prune`; -1 for none.
      min_compile_s: programs compiled faster than this are not cached [s].
    """
    import jax
    from jax.experimental.compilation_cache import compilation_cache

    setting = os.environ.get(ENV, "").strip()
    if path is None and setting.lower() in OFF:
        return None
    if path is None and jax.config.jax_compilation_cache_dir:
        return jax.config.jax_compilation_cache_dir      # set by the user (or an earlier enable): kept
    path = os.fspath(path if path is not None else (setting or default_dir()))
    try:
        os.makedirs(path, exist_ok=True)
    except OSError as e:       # a speed-up only: warn and run without it
        warnings.warn(f"compilation cache off: directory {path!r} cannot be created ({e}); "
                      f"set {ENV}=PATH or {ENV}=0", stacklevel=2)
        return None
    jax.config.update("jax_compilation_cache_dir", path)
    jax.config.update("jax_persistent_cache_min_compile_time_secs", float(min_compile_s))
    if max_bytes >= 0:
        prune(path, max_bytes)
    compilation_cache.reset_cache()       # re-read the settings if something compiled already
    return path


def map_count() -> int | None:
    """This process's memory mappings (lines of ``/proc/self/maps``); None where there is none."""
    try:
        with open("/proc/self/maps", "rb") as f:
            return sum(1 for _ in f)
    except OSError:
        return None


def max_map_count() -> int:
    """The kernel's limit on a process's memory mappings (``vm.max_map_count``; 65530 where unread)."""
    try:
        with open("/proc/sys/vm/max_map_count") as f:
            return int(f.read())
    except (OSError, ValueError):
        return 65530


RELEASE_FRACTION = 0.25   # release_if_crowded's threshold, as a fraction of vm.max_map_count


def release_if_crowded(fraction: float | None = None) -> bool:
    """:func:`release` once this process holds more than ``fraction`` of ``vm.max_map_count``
    mappings (always where they cannot be counted; ``fraction`` defaults to ``RELEASE_FRACTION``);
    returns whether it released.

    The stage runner calls it after every stage. Releasing after each one unconditionally made a
    small run reload every program from the persistent cache in each later stage; one stage adds
    at most about 14,000 mappings (the uMPC-ART classifier grid search), so a threshold of a
    quarter of the default 65,530 keeps a process well below the limit.
    """
    n = map_count()
    fraction = RELEASE_FRACTION if fraction is None else fraction
    if n is not None and n <= fraction * max_map_count():
        return False
    release()
    return True


def release() -> None:
    """Drop the compiled programs this process holds in memory (``jax.clear_caches``).

    Every XLA CPU executable keeps memory mappings of its machine code (a few for a small program;
    the uMPC-ART grid search of 32 classifiers added 13,000), and they stay while JAX caches it. A
    process that keeps compiling reaches the kernel's ``vm.max_map_count`` (65530 by default),
    where LLVM's next section allocation fails: "LLVM ERROR: Unable to allocate section memory"
    or a segfault inside XLA's compiler (``docs/results/test_suite.md``). A program needed again
    is recompiled, or loaded from the persistent cache when :func:`enable` turned it on.
    """
    import jax
    jax.clear_caches()

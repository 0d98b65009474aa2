"""Shared pytest fixtures.

Tests run on CPU with the C ``mujoco`` backend. Float64 tests use ``x64`` (a context manager
around ``jax.enable_x64``) so the rest of the suite keeps JAX's float32 default.
"""
import os

os.environ.setdefault("JAX_PLATFORMS", "cpu")
os.environ.setdefault("MPLBACKEND", "Agg")
# The suite is dominated by XLA compile time of many small programs, not by run time: compile with
# most backend optimisations off (same as jax_disable_most_optimizations). Set XLA_FLAGS to override.
os.environ.setdefault("XLA_FLAGS", "--xla_backend_optimization_level=0 --xla_llvm_disable_expensive_passes=true")

import contextlib
import resource
import shutil
import tempfile
from pathlib import Path

import jax
import numpy as np
import pytest

from cmpjax.io import compile_cache

pytest_plugins = ("xdist_crash_rerun",)     # a test whose worker crashed runs once more (see the module)

# XLA's CPU compiler recurses deeply on large programs, and a worker died inside it in five suite
# runs (segfaults in compile and in the compilation cache's write, an abort in executable.serialize;
# docs/results/test_suite.md). A stack overflow on the main thread's 8 MB stack would do that, so
# its limit is raised to 256 MB (checked as the stack grows). That alone did not stop the crashes;
# the memory mappings that compiled programs keep (released after each module, below) are the
# likelier cause.
_soft, _hard = resource.getrlimit(resource.RLIMIT_STACK)
_want = 256 << 20
if _soft != resource.RLIM_INFINITY and _soft < _want:
    resource.setrlimit(resource.RLIMIT_STACK, (_want if _hard == resource.RLIM_INFINITY else min(_want, _hard), _hard))

# One compilation cache per suite run, shared by the xdist workers (they inherit the variable from
# the controller, which creates it): the GIPD pipeline tests rerun the same tiny experiment and load
# its compiled functions instead of compiling them again. Fresh each run, so timings stay cold-start.
if "PYTEST_XDIST_WORKER" not in os.environ and compile_cache.ENV not in os.environ:
    os.environ[compile_cache.ENV] = _SUITE_CACHE = tempfile.mkdtemp(prefix="cmpjax-test-jax-cache-")
else:
    _SUITE_CACHE = None
compile_cache.enable()


@pytest.fixture(autouse=True, scope="module")
def _release_compiled_programs():
    """After each test module, drop the programs it compiled (``compile_cache.release``). A worker
    runs many modules, and each compiled program holds memory mappings: a worker that
    kept them all reached ``vm.max_map_count`` (65530) and died inside XLA's compiler. Programs a
    later module needs load from the suite's compilation cache."""
    yield
    compile_cache.release()


def pytest_unconfigure(config):
    if _SUITE_CACHE:
        shutil.rmtree(_SUITE_CACHE, ignore_errors=True)


@pytest.fixture
def x64():
    """Run the test body with float64 enabled."""
    with jax.enable_x64(True):
        yield


@pytest.fixture(params=["float32", "float64"])
def dtype(request):
    """Parametrise a test over float32 and float64 (float64 enabled for that test)."""
    ctx = jax.enable_x64(True) if request.param == "float64" else contextlib.nullcontext()
    with ctx:
        yield np.dtype(request.param)


@pytest.fixture
def rng():
    return np.random.default_rng(0)


@pytest.fixture
def run_tour():
    """``run_tour(name, run_dir) -> text``: execute ``notebooks/<name>.ipynb`` against a run folder
    (``CMPJAX_RUN``, 2 trials) from ``notebooks/`` and return its code cells' text output."""
    nbformat = pytest.importorskip("nbformat")
    nbclient = pytest.importorskip("nbclient")
    root = Path(__file__).resolve().parents[1]

    def run(name, run_dir):
        nb = nbformat.read(root / "notebooks" / f"{name}.ipynb", as_version=4)
        os.environ["CMPJAX_RUN"], os.environ["CMPJAX_TOUR_TRIALS"] = str(run_dir), "2"
        try:
            nbclient.NotebookClient(nb, timeout=600, kernel_name="python3",
                                    resources={"metadata": {"path": str(root / "notebooks")}}).execute()
        finally:
            os.environ.pop("CMPJAX_RUN")
            os.environ.pop("CMPJAX_TOUR_TRIALS")
        return "".join(o.get("text", "") for c in nb.cells if c.cell_type == "code" for o in c.get("outputs", []))
    return run


def tiny_run(tmp_path_factory, experiment, args) -> Path:
    """Run an experiment (``cmpjax.harness.cli.Experiment``) with CLI ``args`` into a fresh folder;
    returns its run folder (for module fixtures: one tiny run shared by a file's tests)."""
    from cmpjax.harness import cli
    return Path(cli.main(experiment, ["--out", str(tmp_path_factory.mktemp("runs")), *args]))


def load_script(folder: str, name: str):
    """Import ``<repo>/<folder>/<name>.py`` (``experiments/``, ``benchmarks/``: not packages) as a module."""
    import importlib.util
    spec = importlib.util.spec_from_file_location(name, Path(__file__).resolve().parents[1] / folder / f"{name}.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


# Files with the longest runs (module fixtures that train or simulate), scheduled first so the two
# pytest-xdist workers (--dist loadfile) are not left with one long file at the end.
_LONG_FILES_FIRST = ("test_gipd_pipeline.py", "test_dq_cmp_pipeline.py", "test_dq_cmp_foam.py", "test_sweep.py",
                     "test_gipd_policy.py", "test_sim_backends.py", "test_tasks_shoe.py", "test_tasks_foam.py",
                     "test_tank_kmp.py", "test_tank_kmp_ring.py", "test_umpc_art_assembly.py", "test_crp_pipeline.py", "test_crp_hand.py", "test_tasks_boxflip.py", "test_geometry_dual_quaternion.py", "test_crp.py")


def pytest_collection_modifyitems(config, items):
    rank = {name: i for i, name in enumerate(_LONG_FILES_FIRST)}
    items.sort(key=lambda item: rank.get(item.path.name, len(rank)))

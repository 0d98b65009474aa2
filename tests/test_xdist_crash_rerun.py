"""The suite's crash-rerun plugin (tests/xdist_crash_rerun.py) on a throwaway suite run by a real
``pytest -n 2 --dist loadfile`` whose test kills its own worker with SIGSEGV."""
import os
import subprocess
import sys
from pathlib import Path

import pytest

pytest.importorskip("xdist")

_CRASHING = '''
import os, signal
from pathlib import Path

def test_before():
    pass

def test_crashes():
    mark = Path({mark!r})
    runs = int(mark.read_text()) if mark.exists() else 0
    mark.write_text(str(runs + 1))
    if runs < {crashes}:
        os.kill(os.getpid(), signal.SIGSEGV)

def test_after():
    pass

def test_fails_plainly():
    assert {plain_ok}
'''


def _suite(tmp_path, crashes: int, plain_ok: bool):
    tmp_path.mkdir(exist_ok=True)
    (tmp_path / "conftest.py").write_text(
        f"import sys; sys.path.insert(0, {str(Path(__file__).parent)!r})\npytest_plugins = ('xdist_crash_rerun',)\n")
    (tmp_path / "test_crash.py").write_text(_CRASHING.format(mark=str(tmp_path / "runs.txt"), crashes=crashes,
                                                             plain_ok=plain_ok))
    env = {k: v for k, v in os.environ.items() if not k.startswith("PYTEST_")}
    out = subprocess.run([sys.executable, "-m", "pytest", "-n", "2", "--dist", "loadfile", "-p", "no:cacheprovider",
                          "-o", "addopts=", "-q", "-p", "no:faulthandler", str(tmp_path)], cwd=tmp_path, env=env,
                         capture_output=True, text=True, timeout=120)
    return out.returncode, out.stdout + out.stderr, int((tmp_path / "runs.txt").read_text())


def test_a_first_crash_is_rerun_on_a_fresh_worker_and_passes(tmp_path):
    rc, text, runs = _suite(tmp_path, crashes=1, plain_ok=True)
    assert rc == 0, text
    assert runs == 2                                        # the crashed test ran again
    assert "4 passed, 1 rerun" in text, text
    assert "crashed while running" in text and "test_crash.py::test_crashes" in text


def test_a_repeated_crash_and_a_plain_failure_still_fail_the_suite(tmp_path):
    rc, text, runs = _suite(tmp_path / "always", crashes=99, plain_ok=True)
    assert rc == 1 and runs >= 2, text                      # rerun once, then reported (xdist gives up after its restarts)
    assert "FAILED test_crash.py::test_crashes - worker" in text, text
    rc, text, runs = _suite(tmp_path / "plain", crashes=0, plain_ok=False)
    assert rc == 1 and runs == 1, text
    assert "1 failed, 3 passed" in text and "rerun" not in text, text

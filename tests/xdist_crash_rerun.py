"""pytest plugin: a test whose xdist worker process died is run once more on a fresh worker before
it counts as failed.

Why: about one full suite run in two lost a worker to a segfault inside XLA's CPU compiler, each
time in a different test that passes when run again (docs/results/test_suite.md). Under
``--dist loadfile`` xdist already puts the unfinished tests of the crashed worker's file back in
the queue (the crashed test among them) and replaces the worker; it only reports the crash as a
failure. This plugin turns the FIRST crash of a given test into a ``rerun`` report (letter ``R``,
listed in the terminal summary with the worker and test), so the test's outcome is the one of its
run on the fresh worker. A second crash of the same test is reported as the failure it is, so a
test that always crashes still fails the suite. Ordinary failures are never rerun.
"""
import pytest

_CRASHED: list = []          # (worker id, node id) of the crashes turned into reruns, in order


@pytest.hookimpl(optionalhook=True)
def pytest_handlecrashitem(crashitem, report, sched):
    if any(nodeid == crashitem for _, nodeid in _CRASHED):
        return None
    _CRASHED.append((report.node.gateway.id, crashitem))       # xdist sets report.node to the worker
    report.outcome = "rerun"
    return True


def pytest_report_teststatus(report, config):
    if report.outcome == "rerun":
        return "rerun", "R", ("RERUN", {"yellow": True})
    return None


def pytest_terminal_summary(terminalreporter, exitstatus, config):
    if not _CRASHED:
        return
    terminalreporter.section("worker crashes rerun on a fresh worker", sep="-", yellow=True)
    for worker, nodeid in _CRASHED:
        terminalreporter.line(f"worker {worker!r} crashed while running {nodeid}: its file's unfinished "
                              "tests ran again on a fresh worker (docs/results/test_suite.md)")

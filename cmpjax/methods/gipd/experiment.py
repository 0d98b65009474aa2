"""The GIPD experiment's entry points: GIPD vs DP vs ACP on one registered task (Tables II-IV).

``experiment(task)`` is the :class:`cmpjax.harness.cli.Experiment` that ``experiments/gipd_<task>.py``
runs; see :mod:`cmpjax.harness.cli` for the arguments.
"""
from __future__ import annotations

from typing import Sequence

from cmpjax.harness import cli


def experiment(task: str) -> cli.Experiment:
    """The GIPD experiment on registered task ``task`` (``boxflip``, ``boxflip_fr3``, ``mcb``, ``lego``)."""
    return cli.task_experiment("gipd", task, schema="cmpjax.methods.gipd.config:GIPDConfig",
                               pipeline="cmpjax.methods.gipd.pipeline", reuse=True,
                               description="GIPD vs DP vs ACP on {task} ({what}): GIPD Tables II-IV in simulation")


def main(task: str, argv: Sequence[str] | None = None) -> str:
    """Run the GIPD experiment on ``task`` with command-line ``argv``; returns the run folder."""
    return cli.main(experiment(task), argv)

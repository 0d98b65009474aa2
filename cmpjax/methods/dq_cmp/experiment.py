"""The DQ-CMP experiment's entry point: DQ-CMP vs DQ-DMP across controller stiffness (Fig. 6) and
the wrench generalization study (Figs. 9-10) on one registered task.

``experiment(task)`` is the :class:`cmpjax.harness.cli.Experiment` that ``experiments/dq_cmp_<task>.py``
runs; see :mod:`cmpjax.harness.cli` for the arguments.
"""
from __future__ import annotations

from cmpjax.harness import cli


def experiment(task: str) -> cli.Experiment:
    """The DQ-CMP experiment on registered task ``task`` (``shoe``, ``foam``)."""
    return cli.task_experiment("dq_cmp", task, schema="cmpjax.methods.dq_cmp.config:DQCMPConfig",
                               pipeline="cmpjax.methods.dq_cmp.pipeline",
                               description="DQ-CMP vs DQ-DMP on {task} ({what}): DQ-CMP Figs. 4-6 and 9-10 in simulation")

"""The DQ-CMP experiment's entry point: DQ-CMP vs DQ-DMP across controller stiffness (Fig. 6) and
the wrench generalization study (Figs. 9-10) on one registered task.

``experiment(task)`` is the :class:`cmpjax.harness.cli.Experiment` that ``experiments/dq_cmp_<task>.py``
runs; see :mod:`cmpjax.harness.cli` for the arguments.
"""
from __future__ import annotations

from cmpjax.harness import cli


def experiment(task: str) -> cli.Experiment:
    """The DQ-CMP experiment on registered task ``task`` (``shoe``)."""
    from cmpjax.sim.tasks import TASKS
    spec = TASKS.get(task)
    if spec.paper != "dq_cmp":
        raise ValueError(f"task {task!r} belongs to the {spec.paper} experiment, not DQ-CMP's; "
                         f"DQ-CMP tasks: {', '.join(TASKS.names(paper='dq_cmp'))}")
    return cli.Experiment(
        name=f"dq_cmp_{task}", prog=f"dq_cmp_{task}", presets="dq_cmp",
        schema="cmpjax.methods.dq_cmp.config:DQCMPConfig",
        description=f"DQ-CMP vs DQ-DMP on {task} ({spec.description}): DQ-CMP Figs. 4-6 and 9-10 in simulation",
        run="cmpjax.methods.dq_cmp.pipeline:run_pipeline", plan="cmpjax.methods.dq_cmp.pipeline:stage_plan",
        fixed=(f"task={task}",))

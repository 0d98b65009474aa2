"""The GIPD experiment's entry points: GIPD vs DP vs ACP on one registered task (Tables II-IV).

``experiment(task)`` is the :class:`cmpjax.harness.cli.Experiment` that ``experiments/gipd_<task>.py``
runs; see :mod:`cmpjax.harness.cli` for the arguments.
"""
from __future__ import annotations

from typing import Sequence

from cmpjax.harness import cli


def experiment(task: str) -> cli.Experiment:
    """The GIPD experiment on registered task ``task`` (``boxflip``, ``boxflip_fr3``, ``mcb``, ``lego``)."""
    from cmpjax.sim.tasks import TASKS
    spec = TASKS.get(task)
    if spec.paper != "gipd":
        raise ValueError(f"task {task!r} belongs to the {spec.paper} experiment, not GIPD's; "
                         f"GIPD tasks: {', '.join(TASKS.names(paper='gipd'))}")
    return cli.Experiment(
        name=f"gipd_{task}", prog=f"gipd_{task}", presets="gipd", schema="cmpjax.methods.gipd.config:GIPDConfig",
        description=f"GIPD vs DP vs ACP on {task} ({spec.description}): GIPD Tables II-IV in simulation",
        run="cmpjax.methods.gipd.pipeline:run_pipeline", plan="cmpjax.methods.gipd.pipeline:stage_plan",
        fixed=(f"task={task}",), reuse="cmpjax.methods.gipd.pipeline:reuse_data_stages",
        check_reuse="cmpjax.methods.gipd.pipeline:check_data_reusable")


def main(task: str, argv: Sequence[str] | None = None) -> str:
    """Run the GIPD experiment on ``task`` with command-line ``argv``; returns the run folder."""
    return cli.main(experiment(task), argv)

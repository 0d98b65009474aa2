"""Every registered task (cmpjax.sim.tasks.TASKS): its scripted expert succeeds in most trials of
each of its conditions, a do-nothing policy in the same batch fails, and the scene accepts the
conditions the registry declares."""
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from cmpjax.sim import experts
from cmpjax.sim.tasks import TASKS, get_task

# LEGO's diagonal condition was always a slow check (long insertions); it keeps its mark. Of
# uMPC-ART's 13 parts (one scene class) the 12 mm cylinder peg, the 3-prong plug and the wheel
# bearing run by default, in their nominal condition (test_tasks_assembly.py runs the goal error's
# physics on every kind of fixture).
_FAST_ASSEMBLY = {("peg_cyl12", "nominal"), ("plug_3prong", "nominal"), ("brake_bearing", "nominal")}
_SLOW = {("lego", "diagonal")} | {(t.name, c) for t in TASKS if t.paper == "umpc_art" for c in t.conditions
                                  if (t.name, c) not in _FAST_ASSEMBLY}
# CRP's hand tasks have no arm expert (their teleoperator is tested in test_crp_hand.py).
CASES = [pytest.param(t.name, c, marks=pytest.mark.slow if (t.name, c) in _SLOW else ()) for t in TASKS
         if t.paper != "crp" for c in t.conditions]


@pytest.mark.parametrize("name, condition", CASES)
def test_expert_succeeds_and_do_nothing_fails(name, condition):
    task = get_task(name)
    assert condition in task.conditions
    phys = task.sample_physics(jax.random.PRNGKey(5), 4, condition)
    ctl = experts.Either(experts.get_expert(task), experts.Hold())
    s0 = ctl.init_state(jnp.array([True, True, True, False]), experts.initial_obs(task, condition, phys))
    res = experts.run(task, condition, phys, ctl, state0=s0)
    ok = np.asarray(res.success)
    assert ok[:3].sum() >= 2, (name, condition, ok)
    assert not ok[3], (name, condition)

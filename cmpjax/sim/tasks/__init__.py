"""cmpjax.sim.tasks: the task scenes and their registry ``TASKS``.

Each task is declared once, here, as a :class:`TaskSpec`: its scene, its scripted expert, its
conditions (``nominal`` and the paper's challenging one) and the facts a method reads off it.
``get_task(name)`` returns the scene (one instance per name, so its compiled-model cache is
shared); ``python -m cmpjax list`` prints the registry.
"""
from __future__ import annotations

import functools
import importlib
from dataclasses import dataclass
from typing import Literal

from cmpjax.registry import Registry


@dataclass(frozen=True)
class TaskSpec:
    """One registered task.

    Attributes:
      name: registry name, e.g. ``"boxflip"``.
      paper: the paper whose experiment it reproduces (``"gipd"``, ...).
      scene: ``"module:Class"`` under ``cmpjax.sim.tasks`` and its constructor arguments.
      expert: ``"Class"`` in ``cmpjax.sim.experts``, the privileged scripted demonstrator (CRP's hand
        tasks: ``Teleoperator`` of ``cmpjax.methods.crp.teleop``, a person with a glove).
      challenging: the paper's challenging condition (Table IV of GIPD), one of the scene's conditions.
      interaction: which axis carries the correction (GIPD Table I): ``"contact"`` (support along
        the reaction, the executor searches) or ``"motion"`` (resistance along progress).
      description: one line for ``python -m cmpjax list``.
      experiment: the command line (after ``python``) that runs its paper's experiment on it;
        default ``experiments/<paper>_<name>.py``.
    """
    name: str
    paper: str
    scene: str
    expert: str
    challenging: str
    interaction: Literal["contact", "motion"]
    description: str
    scene_args: tuple = ()
    experiment: str = ""

    @property
    def command(self) -> str:
        return self.experiment or f"experiments/{self.paper}_{self.name}.py"

    def make_scene(self):
        module, cls = self.scene.split(":")
        return getattr(importlib.import_module(f"cmpjax.sim.tasks.{module}"), cls)(*self.scene_args)

    @property
    def conditions(self) -> tuple[str, str]:
        return ("nominal", self.challenging)


# uMPC-ART's parts (sim/tasks/assembly_parts.py), each held in a compliant grasp, 0.5 mm clearance:
# (part, registered task name, description); the scene takes its name from here.
ASSEMBLY_TASKS = (*((f"cyl{d}", f"peg_cyl{d}", f"insert a {d} mm cylinder peg into its hole") for d in (8, 12, 16)),
             *((f"sq{d}", f"peg_sq{d}", f"insert a {d} mm square (orthogonal) peg into its hole") for d in (8, 12, 16)),
             *((f"gear{d}", f"gear_{d}", f"put a {d} mm gear onto its 10 mm shaft") for d in (20, 40, 60)),
             ("plug2", "plug_2prong", "insert a 2-prong plug into its socket"),
             ("plug3", "plug_3prong", "insert a 3-prong plug into its socket"),
             ("bearing", "brake_bearing", "put the wheel bearing (30 mm bore) onto the spindle"),
             ("disc", "brake_disc", "put the wheel disc (60 mm bore) onto the wheel hub"))
TASKS: Registry[TaskSpec] = Registry("task")
for _spec in (
    TaskSpec("boxflip", "gipd", "boxflip:BoxFlip", "BoxFlipExpert", "heavy", "contact",
             "flip a box against a wall with a compliant finger (3-DoF tool robot)"),
    TaskSpec("boxflip_fr3", "gipd", "boxflip:BoxFlip", "BoxFlipExpert", "heavy", "contact",
             "the BoxFlip scene on the 7-DoF Franka FR3", scene_args=("fr3",)),
    TaskSpec("mcb", "gipd", "mcb:MCB", "MCBExpert", "low_friction", "motion",
             "toggle a miniature circuit breaker's bistable lever"),
    TaskSpec("lego", "gipd", "lego:Lego", "LegoExpert", "diagonal", "motion",
             "press a LEGO brick onto its studs"),
    TaskSpec("shoe", "dq_cmp", "shoe:ShoeSole", "ShoeExpert", "strong_adhesion", "motion",
             "peel a glued shoe sole off with the FR3 holding its tab"),
    TaskSpec("foam", "dq_cmp", "foam:FoamInBox", "FoamExpert", "stiff_foam", "motion",
             "two FR3s bend a stiff foam strip into a U and lower it into a box"),
    *(TaskSpec(name, "umpc_art", "assembly:Assembly", "PegExpert", "uncertain", "motion", what, scene_args=(part,),
               experiment=f"experiments/umpc_art_assembly.py eval.parts=[{name}]") for part, name, what in ASSEMBLY_TASKS),
    TaskSpec("hand_grasp", "crp", "hand_grasp:HandScene", "Teleoperator", "free_space", "contact",
             "a LEAP-like hand grasps and lifts ten objects of different stiffness (teleoperated)",
             scene_args=("grasp",), experiment="experiments/crp_grasp.py"),
    TaskSpec("bottle_hold", "crp", "hand_grasp:HandScene", "Teleoperator", "rising_load", "contact",
             "a LEAP-like hand grasps an empty bottle and holds it while 250 g of water are poured in",
             scene_args=("bottle",), experiment="experiments/crp_bottle.py"),
):
    TASKS.register(_spec)


@functools.lru_cache(maxsize=None)
def get_task(name: str):
    """The task scene called ``name`` (a registered :class:`TaskSpec`)."""
    return TASKS.get(name).make_scene()

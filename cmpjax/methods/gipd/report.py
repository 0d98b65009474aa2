"""The GIPD experiment's report: Tables II-IV, per-trial outcomes, checkpoint selection, figures.

Written by the shared results writer (:mod:`cmpjax.harness.results`) into the run folder:
``tables.md``, ``metrics.json``, ``fig_success.png`` (success with 95% intervals and the stacked
trial outcomes per method and condition), ``fig4_<method>_rollout.png`` (GIPD Fig. 4, per method)
and the list of the clips stage's GIFs (``clips/*.gif``).
"""
from __future__ import annotations

import json
import os

from cmpjax.eval import tables
from cmpjax.harness import results as hresults
from cmpjax.io.runs import atomic_write_json, atomic_write_text
from cmpjax.methods import METHODS


def _clips_markdown(clips: dict | None) -> str:
    """The clips stage's GIFs (or why it was skipped) as a Markdown section ('' without one)."""
    if not clips:
        return ""
    if "skipped" in clips:
        return f"### Clips\n\nSkipped: {clips['skipped']}\n"
    rows = [[f"`{c['clip']}`", c["method"], c["condition"], str(c["trial"]), c["outcome"]] for c in clips["clips"]]
    return ("### Clips (rendered from the logged states; blue: commanded stiffness, red: sensed force)\n\n"
            + tables.markdown_table(["Clip", "Method", "Condition", "Trial", "Outcome"], rows) + "\n")


def render_report(run_dir: str, cfg, info: dict, results: dict, eval_logs: dict[str, str] | None) -> str:
    """Write ``tables.md``, ``metrics.json`` (``info`` + ``results``) and the figures into ``run_dir``;
    returns the Markdown. ``cfg``: the run's ``GIPDConfig``; ``info`` holds ``task, backend,
    device, seed, train_seed``; ``eval_logs`` maps methods to their nominal evaluation logs
    (``eval_<method>_nominal.npz``) for the Fig. 4 plot of each (``fig4_<method>_rollout.png``)."""
    from cmpjax.sim.tasks import TASKS
    task = info["task"]
    challenging = TASKS.get(task).challenging
    seeds = f"seed {cfg.seed}" + ("" if info["train_seed"] == cfg.seed else f" (train seed {info['train_seed']})")
    caption = (f"cmpjax simulation, task {task}, backend {info['backend']} on {info['device']}, {seeds}, "
               f"{cfg.demos.n} expert demos, {cfg.eval.nominal_trials} nominal / "
               f"{cfg.eval.challenging_trials} challenging trials per method")
    tm = results["timing"]
    fmt = lambda v: "-" if v is None else f"{v:.3f}"
    t2 = tables.markdown_table(["Task", "Adm. F1", "Adm. BAcc", "Complete F1", "Complete BAcc"],
                               [[task, fmt(tm["admittance"]["f1"]), fmt(tm["admittance"]["bacc"]),
                                 fmt(tm["complete"]["f1"]), fmt(tm["complete"]["bacc"])]])
    names = {m.name: m.display for m in METHODS}
    ev = results["eval"]
    sel = results.get("select", {})
    per_step = lambda r: ", ".join(f"{k}: {v}/{r['n']}" for k, v in r["candidates"].items()) or "-"
    picked = tables.markdown_table(
        ["Method", "Validation successes per checkpoint step", "Selected step"],
        [[names[m] + ("" if i == 0 else f" (restart {i})"), per_step(ri),
          ("final" if ri["selected_step"] is None else str(ri["selected_step"]))
          + (" (policy)" if "restarts" in r and i == r["selected_restart"] else "")]
         for m, r in sel.items() for i, ri in enumerate(r.get("restarts", [r]))])
    md = "\n".join([
        f"# GIPD {task}: results\n",
        f"### Table II: episode-grouped agreement of the timing predictors with curriculum labels\n\n{t2}\n\n_{caption}_\n",
        hresults.success_markdown("Table III: nominal-condition task success", {task: ev["nominal"]}, caption, names),
        hresults.success_markdown(f"Table IV: challenging-condition task success ({challenging})",
                                  {task: ev["challenging"]}, caption, names),
        f"### Per-trial outcomes\n\n{hresults.reasons_markdown(ev, names)}\n",
        f"### Checkpoint selection (nominal validation worlds, not the evaluation worlds)\n\n{picked}\n",
        _clips_markdown(results.get("clips")),
        f"### Curriculum\n\n```json\n{json.dumps(results['curriculum'], indent=1)}\n```\n",
    ])
    atomic_write_text(os.path.join(run_dir, "tables.md"), md)
    atomic_write_json(os.path.join(run_dir, "metrics.json"), {**info, **results})
    if cfg.eval.plot:
        hresults.comparison_figure({"nominal": ev["nominal"], challenging: ev["challenging"]},
                                   os.path.join(run_dir, "fig_success.png"), f"GIPD {task}: {caption}", names)
        from cmpjax.eval import plots
        from cmpjax.methods.gipd.episodes import Episodes
        for m, path in (eval_logs or {}).items():
            if m in ev["nominal"]:
                plots.gip_rollout_figure(Episodes.load(path), 0, os.path.join(run_dir, f"fig4_{m}_rollout.png"),
                                         title=f"{names[m]} {task}")
    return md

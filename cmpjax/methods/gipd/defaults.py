"""The GIPD experiment's config schema and CPU defaults (every legal key appears here).

Presets in ``configs/gipd/`` override a subset; ``key=value`` on the command line overrides any.
The defaults are the small CPU preset: they finish on a 2-core laptop-class CPU in ~15 minutes
with the paper's trial counts (20 nominal, 10 challenging, per method).
"""

DEFAULTS = {
    "task": "boxflip",
    "seed": 0,                  # worlds, demonstrations, curriculum and timing classifiers
    "train_seed": None,         # network init, validation split, minibatches; None = seed
    "split_seed": None,         # validation split of the policy trainings alone; None = train_seed
                                # (fix it to vary only init and minibatches across train seeds)
    "backend": "auto",          # mujoco | mjx | auto (mjx when JAX sees a GPU)
    "n_threads": 2,             # C-engine workers (mujoco backend)
    "parallel": "process",      # mujoco backend workers: process (scales with cores; ~0.5 s to start)
                                # or thread (GIL-bound); the same results bit for bit
    "episode_s": None,          # episode length [s]; None = the task's own (smoke tests shorten it)
    "demos": {
        "n": 16,                # scripted expert demonstrations (kinesthetic stand-in)
        "keep_failed": False,   # keep expert episodes that failed (default: successes only)
    },
    "labels": {                 # GIPD eqs. 5-7
        "half_width": 10,       # half-width of the axis window W_i, in 50 Hz log frames (0.2 s)
        "f_low": 0.5,           # N, eq. 6
        "f_high": 4.0,          # N, eq. 6
        "k_max": 1500.0,        # N/m, along n without contact
        "k_min": 300.0,         # N/m, along n under full contact
        "k_perp": 1500.0,       # N/m, orthogonal to n
        "smooth_frames": 10,    # moving average of the stiffness labels (50 Hz frames)
    },
    "policy": {
        "obs_history": 2,       # h_o
        "horizon": 16,          # H, policy-rate steps of each primitive
        "n_basis": 6,           # ProDMP basis functions per channel
        "diffusion_steps": 50,  # training noise levels
        "ddim_steps": 8,        # sampling steps at execution
        "down_dims": [32, 64],  # U-Net widths
        "obs_embed": 64,
        "cond_rates": True,     # network sees the boundary's rates (GIPD and DP); False: observation only
                                # (BoxFlip default preset, 6 trainings: GIPD 59/300 nominal, 6/120 heavy
                                # without them vs 135/300, 35/120 with them)
        "k_ref": 1500.0,        # N/m, unit of the GIP stiffness channel
        "chain_rates": "pose",  # rates the next plan's boundary inherits: "pose" (K, n: values only) or "all"
        "anchor": "reference",  # where each plan starts: "reference" (previous plan's end) or "measured" (TCP pose)
        "clip_stiffness": False,  # clip commanded stiffness into its labels' range (GIPD: [labels.k_min,
                                  # max(k_max, k_perp)]; ACP: [acp.k_low, acp.k_high]); DP's is fixed
    },
    "train": {
        "steps": 1500,
        "batch_size": 64,
        "lr": 1e-3,
        "warmup": 100,
        "ema": 0.995,
        "val_every": 500,
        "ckpt_every": 500,
    },
    "select": {                 # checkpoint choice by closed-loop success (the denoising loss does not predict it)
        "trials": 10,           # nominal validation worlds per candidate (own key, never the evaluation
                                # worlds); 0 keeps the final weights
        "candidates": 3,        # the last this many checkpoints (every train.ckpt_every steps) compete
        "restarts": 1,          # trainings per method at most (fresh init and minibatch seeds, same data
                                # and split); a restart's policy replaces the earlier only if better
        "accept": 0.5,          # validation success fraction that ends the restarts
    },
    "timing": {                 # A_i / Z_i classifiers and the curriculum (GIPD Sec. III-A)
        "steps": 600,
        "stages": 3,            # replay (M0 labels) + 2 autonomous stages (Nice Try, Successful)
        "lead_s": 1.5,          # admittance-required interval leading to the failure frontier [s] (~ the contact phase)
        "margin_frames": 1,     # ambiguous transition frames excluded
        "completion_frames": 3, # final frames of successes labelled complete
    },
    "acp": {
        "k_high": 1500.0,       # N/m, ACP's stiff directions
        "k_low": 200.0,         # N/m, lowest predicted stiffness
        "max_pos_step": 0.03,   # m, safety filter (GIPD Sec. IV-C)
        "max_rot_step": 0.524,  # rad, safety filter
    },
    "dp": {
        "stiffness": 1500.0,    # N/m, DP's fixed translational stiffness
    },
    "executor": {               # GIPD eqs. 19-23 (other admittance.Params fields keep their module defaults)
        "v_search": 0.05,       # m/s, inward search speed while support is lost
        "v_max": 0.05,          # m/s, progress speed at high resistance
        "rho_max": 0.03,        # m, correction limit
    },
    "impedance": {
        "k_rot": 30.0,          # Nm/rad
        "damping_ratio": 1.0,
    },
    "eval": {
        "methods": ["gipd", "acp", "dp"],
        "nominal_trials": 20,
        "challenging_trials": 10,
        "plot": True,
    },
}

"""The embedded default: DriftingVLA on the MJX tabletop suites, sized for this machine.

    python -m driftjax.train --config tabletop.py

Generates the scripted demonstrations on first use (cached under data/),
trains, then evaluates on the suites and prints the success table. On a GPU: the `small`
preset (224 px cameras), 50 demos per task, MJX evaluation of 50 episodes per task; on a
CPU: the `tiny` preset (32 px), a handful of demos per task and few steps, and a short
evaluation on MuJoCo C physics, so the whole job finishes in minutes.
Every paper variant is a flag away: --config.method=flow | meanflow | snapflow,
--config.drift.geometry=chunk | step, --config.init.from=RUN --config.init.expert=keep
(Warm-start), --config.train.freeze_backbone=True (Expert-only).
"""

import jax

from driftjax.train_config import base_config


def get_config():
    gpu = any(d.platform == "gpu" for d in jax.devices())
    c = base_config()
    c.name = "tabletop"
    c.method = "drift"
    c.model.preset = "small" if gpu else "tiny"
    c.model.dtype = "bfloat16" if gpu else "float32"
    c.model.action_horizon = 10
    c.model.max_token_len = 160  # byte tokens: the longest instruction + 8 state values is ~141
    c.drift.num_siblings = 8 if gpu else 4
    c.data.path = ""  # "" -> data/tabletop-<suites>-<px>-<n>demos-s<seed>, generated once
    c.data.generate = True
    c.data.generate_suites = "all"
    c.data.generate_episodes_per_task = 50 if gpu else 4
    c.train.steps = 20_000 if gpu else 300
    c.train.batch_size = 64 if gpu else 16
    c.train.lr = 3e-4 if gpu else 1e-3
    c.train.warmup_steps = 500 if gpu else 30
    c.train.end_lr_ratio = 0.05
    c.train.ema_decay = 0.999 if gpu else 0.95
    c.train.log_every = 50 if gpu else 25
    c.train.save_every = 2_000 if gpu else 100
    # On a CPU the evaluation steps MuJoCo C physics from the host (MJX is impractically
    # slow there); on a GPU it is one jitted MJX scan per suite.
    c.eval.enabled = True
    c.eval.episodes_per_task = 50 if gpu else 2
    return c

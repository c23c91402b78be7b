"""The paper's LIBERO recipe (DriftingVLA on pi0.5, openpi's LIBERO settings).

    python -m driftjax.train --config libero.py --config.data.path=/data/libero \
        --config.init.from=/ckpt/pi05_base/params

pi0.5 preset (So400m/14 + Gemma-2B + Gemma-300M expert), G=8 siblings, action horizon 10
(execute 5, then replan), AdamW (0.9, 0.95), warmup + cosine decay, clip 1.0, EMA 0.999,
bf16 compute with fp32 params, 50k steps at global batch 32. With ``init.from`` the backbone
comes from the checkpoint and the action expert is fresh (DriftingVLA's recipe).
"""

from driftjax.train_config import base_config


def get_config():
    c = base_config()
    c.name = "libero"
    c.method = "drift"
    c.model.preset = "pi05"
    c.model.dtype = "bfloat16"
    c.model.action_horizon = 10
    c.drift.geometry = "pdtd"
    c.drift.num_siblings = 8
    c.train.steps = 50_000
    c.train.batch_size = 32
    c.train.lr = 5e-5
    c.train.warmup_steps = 1_000
    c.train.end_lr_ratio = 0.05
    c.train.ema_decay = 0.999
    c.train.fsdp = -1  # 3.3B params: shard params and optimizer state over every device
    c.train.save_every = 5_000
    c.train.keep_every = 10_000
    c.data.feature_map = "auto"  # openpi's LIBERO conversion or LeRobot names
    c.eval.replan_steps = 5
    return c

"""The smallest end-to-end config, for tests: tiny model, a few steps, small batches."""

from driftjax.train_config import base_config


def get_config():
    c = base_config()
    c.name = "tiny"
    c.model.preset = "tiny"
    c.model.dtype = "float32"
    c.model.max_token_len = 96  # byte tokens: instruction + discretized state
    c.drift.num_siblings = 4
    c.train.steps = 20
    c.train.batch_size = 8
    c.train.lr = 1e-3
    c.train.warmup_steps = 5
    c.train.ema_decay = 0.9
    c.train.log_every = 5
    c.train.save_every = 10
    c.data.prefetch = 1
    return c

"""Defaults shared by every training config; configs/*.py start from `base_config()`."""

import ml_collections


def base_config() -> ml_collections.ConfigDict:
    c = ml_collections.ConfigDict()
    c.name = "base"
    # drift | flow | meanflow | snapflow.
    c.method = "drift"
    c.seed = 42
    # Run directory; "" -> runs/<name>-<method>[-<geometry>]-s<seed>.
    c.run_dir = ""

    c.model = ml_collections.ConfigDict()
    c.model.preset = "tiny"  # tiny | small | pi05 | auto (small on GPU, tiny on CPU)
    c.model.dtype = ""  # "" keeps the preset's compute dtype; float32 | bfloat16
    c.model.action_horizon = 10  # H
    c.model.max_token_len = 0  # 0 keeps the preset's
    c.model.image_size = 0  # camera resolution in px; 0 keeps the preset's
    # Time inputs' embedding: pi05 | smooth | "" (smooth for meanflow, whose target
    # differentiates through its time inputs; pi05, openpi's, for every other method).
    c.model.time_embedding = ""

    c.drift = ml_collections.ConfigDict()
    c.drift.geometry = "pdtd"  # pdtd | chunk | step
    c.drift.num_siblings = 8  # G
    c.drift.temperatures = (0.02, 0.05, 0.2)
    # Not the paper's: weight each group's loss by its coordinate scale eta, so every
    # channel's gradient has the field's size whatever its ruler (docs/drifting.md, "Where
    # the gradient goes"). False is DriftingVLA as published.
    c.drift.equalize_gradient = False

    c.init = ml_collections.ConfigDict()
    # A driftjax run directory (e.g. a flow-trained one) or an openpi params checkpoint.
    c.init["from"] = ""
    # fresh: re-initialize the action expert and its projections, keep the backbone
    # (DriftingVLA's recipe); keep: keep the loaded expert too (the Warm-start ablation).
    c.init.expert = "fresh"

    c.train = ml_collections.ConfigDict()
    c.train.steps = 1000
    c.train.batch_size = 32  # global, over all devices
    c.train.lr = 2.5e-5
    c.train.warmup_steps = 100
    c.train.end_lr_ratio = 0.1
    c.train.b1 = 0.9
    c.train.b2 = 0.95
    c.train.weight_decay = 1e-10
    c.train.grad_clip = 1.0
    c.train.ema_decay = 0.999
    c.train.freeze_backbone = False  # the Expert-only ablation
    c.train.fsdp = 1  # devices on the fsdp mesh axis (-1: all)
    c.train.min_shard_size = 2**18
    c.train.log_every = 10
    c.train.save_every = 500
    c.train.keep_last = 3
    c.train.keep_every = 0  # 0: none kept beyond the last ones
    c.train.progress = True

    c.data = ml_collections.ConfigDict()
    c.data.path = ""  # a LeRobot v2.1 / v3.0 dataset directory
    c.data.feature_map = "auto"  # auto | libero | lerobot
    c.data.prefetch = 2
    c.data.tokenizer = "byte"  # byte | sentencepiece
    c.data.tokenizer_path = ""
    # Generate the MJX tabletop demonstrations into data.path first if it is absent.
    c.data.generate = False
    c.data.generate_suites = "all"
    c.data.generate_episodes_per_task = 50

    c.eval = ml_collections.ConfigDict()
    c.eval.enabled = False  # evaluate in the MJX tabletop suites after training
    c.eval.suites = "all"
    c.eval.episodes_per_task = 50
    c.eval.replan_steps = 5
    c.eval.num_steps = 10  # flow integration steps (10: pi0.5; 1: pi0.5-1step)
    c.eval.use_ema = True
    return c

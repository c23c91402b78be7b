"""A trained policy loaded from its run directory, ready for inference.

Evaluation and the policy server share this: it restores the (EMA) params, the model and
training configs and the normalization stats from a checkpoint, and turns raw robot
observations into unnormalized action chunks with exactly the training-time transforms.
"""

from __future__ import annotations

import dataclasses
import pathlib
from typing import Sequence

import jax
import jax.numpy as jnp
import numpy as np

from driftjax import checkpoint as ckpt_lib
from driftjax import inputs, models
from driftjax.data import NormStats, unnormalize
from driftjax.data.transforms import prepare_observation

ONE_PASS_METHODS = ("drift",)  # heads that generate in one pass: integration steps mean nothing


@dataclasses.dataclass
class LoadedPolicy:
    """Params + configs + norm stats of one checkpoint.

    Attributes:
      run_dir: the run directory it came from; step: the checkpoint's step.
      method: drift | flow | meanflow | snapflow; model_config: the `ModelConfig`.
      params: the params pytree (EMA by default); norm_stats: the training data's stats.
      config: the resolved training config (a dict); action_dim: valid action channels.
    """

    run_dir: pathlib.Path
    step: int
    method: str
    model_config: models.ModelConfig
    params: dict
    norm_stats: NormStats
    config: dict
    action_dim: int
    state_dim: int
    num_cameras_trained: int
    cameras: tuple  # the dataset's camera names, in the model's camera order
    tokenizer: object = None  # the training config's tokenizer (None: byte-level)

    def default_num_steps(self) -> int:
        """Integration steps: 1 for one-step heads, else the config's eval setting (10)."""
        return 1 if self.method in ("drift", "meanflow", "snapflow") else int(self.config["eval"]["num_steps"])

    def num_steps_or_default(self, num_steps: int | None) -> int:
        """The integration steps the sampler takes: the ones a caller asked for, the method's
        default where it asked for none, and always 1 for a drifting head (one pass)."""
        if self.method in ONE_PASS_METHODS:
            return 1
        return self.default_num_steps() if num_steps is None else int(num_steps)

    def ignored_steps_notice(self, num_steps: int | None) -> str | None:
        """The line to show a caller whose requested ``num_steps`` this head does not use
        (a drifting head generates in one pass); None when the request is honoured."""
        if num_steps is None or self.num_steps_or_default(num_steps) == num_steps:
            return None
        return f"--num-steps {num_steps} ignored: {self.method} heads generate in one pass"

    def sample_normalized(self, obs: models.Observation, key: jax.Array, *, num_steps: int | None = None) -> jax.Array:
        """(B, H, 32) chunks in the normalized action space."""
        steps = self.num_steps_or_default(num_steps)
        return models.sample_actions(self.params, self.model_config, obs, key, method=self.method, num_steps=steps)

    def observation(self, images: Sequence[np.ndarray], state: np.ndarray, prompt: str):
        """One raw observation -> a batch-1 `Observation` (the loader's transforms)."""
        prepared = prepare_observation(
            images,
            state,
            prompt,
            norm_stats=self.norm_stats,
            image_size=self.model_config.image_size,
            num_cameras=max(self.num_cameras_trained, len(images)),
        )
        imgs, mask = inputs.images_to_model(prepared["images"], prepared["image_mask"], self.model_config.num_cameras)
        tokens, token_mask = inputs.prompt_tokens(
            prepared["prompt"], prepared["state"], prepared["state_mask"], max_len=self.model_config.max_token_len,
            tokenizer=self.tokenizer,
        )
        return models.Observation(images=imgs, image_mask=mask, tokens=tokens, token_mask=token_mask)

    def unnormalize_actions(self, chunk: np.ndarray) -> np.ndarray:
        """(..., H, 32) normalized -> (..., H, action_dim) in the dataset's units."""
        return np.asarray(unnormalize(np.asarray(chunk)[..., : self.action_dim], self.norm_stats["actions"]))

    def infer(self, images, state, prompt, key: jax.Array, *, num_steps: int | None = None) -> np.ndarray:
        """Raw images (H, W, 3) uint8 list, raw state, prompt -> (H, action_dim) float32."""
        obs = self.observation(images, state, prompt)
        chunk = self.sample_normalized(obs, key, num_steps=num_steps)
        return self.unnormalize_actions(np.asarray(chunk)[0]).astype(np.float32)


def load_policy(run_dir, *, step: int | None = None, use_ema: bool = True, dtype: str | None = None) -> LoadedPolicy:
    """Restores a policy from a driftjax run directory.

    Args:
      run_dir: a directory written by `driftjax.train`.
      step: checkpoint step (default: the latest).
      use_ema: the EMA params (default) or the raw ones.
      dtype: override the compute dtype ("float32" | "bfloat16").
    Raises:
      CheckpointError: no checkpoint, or a damaged one.
    """
    run_dir = pathlib.Path(run_dir)
    meta = ckpt_lib.load_run_meta(run_dir, step)
    saved = models.saved_model_fields(meta["model_config"])
    if dtype:
        saved["dtype"] = dtype
    model_config = models.ModelConfig(**saved)
    method = meta["method"]
    shapes = jax.eval_shape(lambda k: models.init_params(model_config, k, method=method), jax.random.key(0))
    checkpointer = ckpt_lib.Checkpointer(run_dir)
    try:
        restored = checkpointer.restore_params({"params": shapes, "ema_params": shapes}, meta["step"])
    finally:
        checkpointer.close()
    norm_stats = NormStats.from_json(meta["norm_stats"])
    return LoadedPolicy(
        run_dir=run_dir,
        step=int(meta["step"]),
        method=method,
        model_config=model_config,
        params=jax.tree.map(jnp.asarray, restored["ema_params" if use_ema else "params"]),
        norm_stats=norm_stats,
        config=meta["config"],
        action_dim=norm_stats["actions"].dim,
        state_dim=norm_stats["state"].dim,
        num_cameras_trained=int(meta.get("num_cameras", model_config.num_cameras)),
        cameras=tuple(meta.get("cameras", ("image", "wrist_image"))),
        tokenizer=models.tokenizer.get_tokenizer(
            meta["config"]["data"]["tokenizer"], meta["config"]["data"]["tokenizer_path"] or None
        ),
    )

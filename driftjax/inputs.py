"""From a data batch (numpy, dataset-agnostic) to the model's inputs.

The data loader knows nothing of the model and the model nothing of datasets (openpi's
split); this module is the one place where they meet: images become floats in [-1, 1],
cameras are padded or checked against the model's camera count, and the prompt plus the
discretized normalized state become text tokens, as pi0.5 does.
"""

from __future__ import annotations

from typing import Any, Mapping

import numpy as np

from driftjax.models import Observation
from driftjax.models.tokenizer import tokenize_batch


def images_to_model(images: np.ndarray, image_mask: np.ndarray, num_cameras: int):
    """(B, N, S, S, 3) uint8 and (B, N) bool -> (B, num_cameras, S, S, 3) float32 in [-1, 1].

    Missing cameras (N < num_cameras) are zero images with mask False.
    """
    images = np.asarray(images)
    batch, cams = images.shape[:2]
    if cams > num_cameras:
        raise ValueError(f"batch has {cams} cameras but the model takes {num_cameras}")
    out = images.astype(np.float32) / 127.5 - 1.0
    mask = np.asarray(image_mask, bool)
    if cams < num_cameras:
        pad = np.zeros((batch, num_cameras - cams, *images.shape[2:]), np.float32)
        out = np.concatenate([out, pad], axis=1)
        mask = np.concatenate([mask, np.zeros((batch, num_cameras - cams), bool)], axis=1)
    return out, mask


def prompt_tokens(prompts, state, state_mask, *, max_len: int, tokenizer=None):
    """pi0.5's prompt: instruction + discretized valid state dims -> (B, L) ids and mask."""
    states = None
    if state is not None:
        states = [np.asarray(s)[np.asarray(m, bool)] for s, m in zip(state, state_mask)]
    return tokenize_batch(list(prompts), states, max_len=max_len, tokenizer=tokenizer)


def model_batch(batch: Mapping[str, Any], model_config, tokenizer=None, *, with_state=True) -> dict:
    """A loader batch -> {"obs": Observation, "actions", "dim_mask", "step_mask"} (numpy).

    Args:
      batch: the loader's dict (see docs/data.md): images (B, N, S, S, 3) uint8,
        image_mask (B, N), state (B, 32) normalized, state_mask (B, 32), actions (B, H, 32)
        normalized, dim_mask (B, 32), step_mask (B, H), prompt (list of B str).
      model_config: the `ModelConfig` (camera count, text length, image size).
      tokenizer: a tokenizer from `driftjax.models.tokenizer` (byte-level by default).
      with_state: put the discretized state in the prompt (pi0.5 does).
    """
    images, image_mask = images_to_model(batch["images"], batch["image_mask"], model_config.num_cameras)
    if images.shape[2] != model_config.image_size:
        raise ValueError(
            f"images are {images.shape[2]}px but the model expects {model_config.image_size}px; "
            "set the loader's image_size to the model's"
        )
    tokens, token_mask = prompt_tokens(
        batch["prompt"],
        batch["state"] if with_state else None,
        batch.get("state_mask"),
        max_len=model_config.max_token_len,
        tokenizer=tokenizer,
    )
    obs = Observation(images=images, image_mask=image_mask, tokens=tokens, token_mask=token_mask)
    return {
        "obs": obs,
        "actions": np.asarray(batch["actions"], np.float32),
        "dim_mask": np.asarray(batch["dim_mask"], bool),
        "step_mask": np.asarray(batch["step_mask"], bool),
    }

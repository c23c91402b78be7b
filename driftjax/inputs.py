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


# --------------------------------------------------------------------------------------
# On-device prompts, for rollouts that never leave the accelerator.

_STATE_PREFIX, _STATE_SUFFIX = ", State: ", ";\nAction: "


def prompt_heads(instructions, *, max_len: int) -> tuple[np.ndarray, np.ndarray]:
    """Host side, once per task: BOS + "Task: <instruction>, State: " as byte-token ids.

    Returns (T, max_len) int32 ids (0-padded) and (T,) int32 lengths; feed one row and its
    length to `device_prompt_tokens`. Byte tokenizer only (its ids are byte + 3).
    """
    from driftjax.models.tokenizer import BOS_ID  # noqa: PLC0415

    heads = np.zeros((len(instructions), max_len), np.int32)
    lengths = np.zeros((len(instructions),), np.int32)
    for i, text in enumerate(instructions):
        cleaned = text.strip().replace("_", " ").replace("\n", " ")
        ids = [BOS_ID] + [b + 3 for b in f"Task: {cleaned}{_STATE_PREFIX}".encode("utf-8")]
        ids = ids[:max_len]
        heads[i, : len(ids)] = ids
        lengths[i] = len(ids)
    return heads, lengths


def device_prompt_tokens(head_ids, head_len, state, *, max_len: int):
    """pi0.5's state prompt built in JAX, identical to `prompt_tokens` with the byte tokenizer.

    Args:
      head_ids: (max_len,) int32 and head_len () int32, from `prompt_heads`.
      state: (S,) float32 normalized valid state dims (discretized into 256 bins here).
      max_len: output length (longer prompts are cut, as on the host).
    Returns:
      tokens (max_len,) int32, mask (max_len,) bool.
    """
    import jax.numpy as jnp  # noqa: PLC0415

    edges = jnp.linspace(-1.0, 1.0, 257)[:-1]
    bins = jnp.digitize(state, edges) - 1  # (S,), in [-1, 255] like np.digitize - 1
    digit = lambda x: x + ord("0") + 3  # noqa: E731
    neg = bins < 0
    b = jnp.abs(bins)
    hundreds, tens, ones = b // 100, (b // 10) % 10, b % 10
    n_digits = 1 + (b >= 10) + (b >= 100)
    # Up to 4 chars per value: [-]digits, then a space (none after the last value).
    chars = jnp.stack([digit(hundreds), digit(tens), digit(ones)], axis=-1)  # (S, 3)
    start = 3 - n_digits  # first used digit column
    cols = jnp.arange(3)[None, :]
    digit_valid = cols >= start[:, None]
    minus = jnp.full((state.shape[0], 1), ord("-") + 3)
    space = jnp.full((state.shape[0], 1), ord(" ") + 3)
    pieces = jnp.concatenate([minus, chars, space], axis=-1)  # (S, 5)
    is_last = jnp.arange(state.shape[0]) == state.shape[0] - 1
    valid = jnp.concatenate([neg[:, None], digit_valid, ~is_last[:, None]], axis=-1)
    lengths = jnp.sum(valid, axis=-1)
    offsets = head_len + jnp.cumsum(lengths) - lengths  # start of each value's piece
    within = jnp.cumsum(valid, axis=-1) - 1
    pos = jnp.where(valid, offsets[:, None] + within, max_len)
    tokens = jnp.where(jnp.arange(max_len) < head_len, head_ids, 0)
    tokens = tokens.at[pos.reshape(-1)].set(pieces.reshape(-1), mode="drop")
    tail = jnp.asarray([c + 3 for c in _STATE_SUFFIX.encode("utf-8")], jnp.int32)
    tail_start = head_len + jnp.sum(lengths)
    tokens = tokens.at[tail_start + jnp.arange(tail.shape[0])].set(tail, mode="drop")
    total = tail_start + tail.shape[0]
    mask = jnp.arange(max_len) < total
    return jnp.where(mask, tokens, 0).astype(jnp.int32), mask

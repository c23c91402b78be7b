"""Per-sample transforms: action chunks with step masks, padding to model width, resizing.

All functions are pure numpy; the loader applies them to a batch at a time.
"""

from __future__ import annotations

import numpy as np
from PIL import Image

MODEL_DIM = 32  # pi0.5 pads state and actions to 32 channels


def chunk_indices(frame: np.ndarray, episode_end: np.ndarray, horizon: int) -> tuple[np.ndarray, np.ndarray]:
    """Rows of the action chunk that starts at each `frame`, and which are real.

    Args:
      frame: (B,) int, dataset rows the chunks start at.
      episode_end: (B,) int, one past the last row of each frame's episode.
      horizon: H, chunk length.
    Returns:
      rows (B, H) int64: frame + t, clipped to the episode's last row, so steps past the end
        repeat the final action (they are masked anyway, and a real action is a harmless
        filler for any loss that forgets the mask);
      step_mask (B, H) bool: frame + t < episode_end.
    """
    if horizon < 1:
        raise ValueError(f"horizon must be >= 1, got {horizon}")
    frame = np.asarray(frame, np.int64)[:, None]
    end = np.asarray(episode_end, np.int64)[:, None]
    rows = frame + np.arange(horizon, dtype=np.int64)[None]
    step_mask = rows < end
    return np.minimum(rows, end - 1), step_mask


def pad_to_dim(x: np.ndarray, dim: int = MODEL_DIM) -> tuple[np.ndarray, np.ndarray]:
    """Zero-pads the last axis of `x` (..., D) to `dim`; returns (padded, dim_mask (dim,) bool)."""
    x = np.asarray(x)
    d = x.shape[-1]
    if d > dim:
        raise ValueError(f"feature has {d} dims, more than the model's {dim}")
    out = np.zeros((*x.shape[:-1], dim), dtype=x.dtype)
    out[..., :d] = x
    mask = np.zeros((dim,), bool)
    mask[:d] = True
    return out, mask


def resize_image(img, size: int | tuple[int, int], pad: bool = True) -> np.ndarray:
    """(H, W, 3) uint8 array (or a PIL image) -> (S_h, S_w, 3) uint8, bilinear.

    With `pad` the aspect ratio is kept and the rest filled with black, as openpi's
    `resize_with_pad` does (square inputs, e.g. LIBERO's 256², are a plain resize).
    """
    sh, sw = (size, size) if isinstance(size, int) else size
    if isinstance(img, Image.Image):
        im = img
        w, h = im.size
    else:
        h, w = img.shape[:2]
        if (h, w) == (sh, sw):
            return np.ascontiguousarray(img, dtype=np.uint8)
        im = Image.fromarray(np.asarray(img, np.uint8))
    if (h, w) == (sh, sw):
        return np.asarray(im, np.uint8)
    if not pad or h * sw == w * sh:
        return np.asarray(im.resize((sw, sh), Image.BILINEAR), np.uint8)
    scale = min(sh / h, sw / w)
    nh, nw = max(1, round(h * scale)), max(1, round(w * scale))
    resized = np.asarray(im.resize((nw, nh), Image.BILINEAR), np.uint8)
    out = np.zeros((sh, sw, resized.shape[2]), np.uint8)
    top, left = (sh - nh) // 2, (sw - nw) // 2
    out[top : top + nh, left : left + nw] = resized
    return out


def prepare_observation(
    images,
    state: np.ndarray,
    prompt: str,
    *,
    norm_stats,
    image_size: int = 224,
    num_cameras: int | None = None,
    model_dim: int = MODEL_DIM,
) -> dict:
    """One robot observation -> the model-input keys of a training batch, batch axis 1.

    Applies exactly the loader's transforms, so a served or evaluated policy sees what it
    was trained on.

    Args:
      images: camera frames (H, W, 3) uint8, in the training feature map's camera order.
      state: (D_s,) raw state.
      prompt: the task string.
      norm_stats: the checkpoint's `NormStats`.
      image_size, num_cameras, model_dim: as given to the `DataLoader`.
    Returns:
      {"images": (1, N_cam, S, S, 3) uint8, "image_mask": (1, N_cam) bool,
       "state": (1, model_dim) float32, "state_mask": (1, model_dim) bool, "prompt": [str]}.
    """
    from driftjax.data.normalize import normalize  # noqa: PLC0415 (keeps this module light)

    images = list(images)
    n = len(images) if num_cameras is None else int(num_cameras)
    if n < len(images):
        raise ValueError(f"{len(images)} camera images but num_cameras={num_cameras}")
    out = np.zeros((1, n, image_size, image_size, 3), np.uint8)
    for i, img in enumerate(images):
        out[0, i] = resize_image(np.asarray(img, np.uint8), image_size)
    s, s_mask = pad_to_dim(normalize(np.asarray(state, np.float32).reshape(-1), norm_stats["state"]), model_dim)
    return {
        "images": out,
        "image_mask": (np.arange(n) < len(images))[None],
        "state": s[None].astype(np.float32),
        "state_mask": s_mask[None],
        "prompt": [str(prompt)],
    }

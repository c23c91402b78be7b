"""Model inputs: host and on-device prompt building agree exactly (pi0.5's state prompt)."""

import jax
import numpy as np
import pytest

from driftjax import inputs
from driftjax.models.tokenizer import tokenize_prompt

INSTRUCTIONS = ["pick up the red cube and place it on the plate", "stack_the cubes"]


@pytest.mark.parametrize("max_len", [128, 40])
def test_device_prompt_tokens_match_the_host_tokenizer(max_len):
    heads, lengths = inputs.prompt_heads(INSTRUCTIONS, max_len=max_len)
    build = jax.jit(jax.vmap(lambda h, n, s: inputs.device_prompt_tokens(h, n, s, max_len=max_len)))
    rng = np.random.default_rng(0)
    states = rng.uniform(-1.3, 1.3, (64, 8)).astype(np.float32)  # out-of-range values too
    states[::4, 3] = 0.0
    states[1::4, :] = np.array([-1.0, 1.0, -0.999, 0.999, 0.5, -0.5, 0.0039, -1.0001])
    task = np.arange(64) % 2
    ids, mask = build(heads[task], lengths[task], states)
    for i in range(64):
        ref_ids, ref_mask = tokenize_prompt(INSTRUCTIONS[task[i]], states[i], max_len=max_len)
        np.testing.assert_array_equal(np.asarray(mask[i]), ref_mask, err_msg=f"mask {i}")
        np.testing.assert_array_equal(np.asarray(ids[i]), ref_ids, err_msg=f"ids {i}")


def test_images_are_scaled_and_missing_cameras_masked():
    imgs = np.full((2, 1, 4, 4, 3), 255, np.uint8)
    out, mask = inputs.images_to_model(imgs, np.ones((2, 1), bool), num_cameras=3)
    assert out.shape == (2, 3, 4, 4, 3) and np.all(out[:, 0] == 1.0) and np.all(out[:, 1:] == 0.0)
    np.testing.assert_array_equal(mask, [[True, False, False]] * 2)
    with pytest.raises(ValueError, match="cameras"):
        inputs.images_to_model(np.zeros((1, 4, 4, 4, 3), np.uint8), np.ones((1, 4), bool), num_cameras=3)

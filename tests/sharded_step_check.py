"""Run with 4 forced host devices: the sharded train step equals the single-device one.

    XLA_FLAGS=--xla_force_host_platform_device_count=4 python tests/sharded_step_check.py

Builds the tiny config's train step on a 1-device mesh, a 4-way data-parallel mesh and a
2x2 data x fsdp mesh (with every parameter above 64 elements sharded), feeds all three the
same batch, and compares the loss and the updated params. Prints a sharding layout dump.
"""

import sys

import jax
import numpy as np

from driftjax import configlib, models, sharding, train


def _batch(model_config, batch_size, seed=0):
    rng = np.random.default_rng(seed)
    s, n = model_config.image_size, model_config.num_cameras
    tokens = rng.integers(1, 200, (batch_size, model_config.max_token_len)).astype(np.int32)
    obs = models.Observation(
        images=rng.uniform(-1, 1, (batch_size, n, s, s, 3)).astype(np.float32),
        image_mask=np.ones((batch_size, n), bool),
        tokens=tokens,
        token_mask=np.arange(model_config.max_token_len)[None] < rng.integers(5, 20, (batch_size, 1)),
    )
    step_mask = np.ones((batch_size, model_config.action_horizon), bool)
    step_mask[0, 6:] = False
    dim_mask = np.arange(model_config.action_dim)[None].repeat(batch_size, 0) < 7
    return {
        "obs": obs,
        "actions": rng.normal(size=(batch_size, model_config.action_horizon, model_config.action_dim)).astype(np.float32),
        "dim_mask": dim_mask,
        "step_mask": step_mask,
    }


def main():
    assert jax.device_count() == 4, f"needs 4 devices, have {jax.device_count()}"
    config, _ = configlib.parse_config_args(["--config", "tiny", "--config.data.path=/unused"])
    with config.unlocked():
        config.train.min_shard_size = 64
    model_config = train.model_config_from(config)
    batch = _batch(model_config, config.train.batch_size)
    results = {}
    for name, devices, fsdp in [("1 device", jax.devices()[:1], 1), ("dp=4", jax.devices(), 1), ("dp=2 x fsdp=2", jax.devices(), 2)]:
        mesh = sharding.make_mesh(fsdp, devices=devices)
        parts = train.build_training(config, model_config, mesh)
        state = parts.init_state()
        placed = sharding.global_batch_from_local(batch, mesh)
        new_state, metrics = parts.step_fn(state, placed)
        results[name] = (float(metrics["loss"]), jax.device_get(new_state["params"]))
        if fsdp > 1:
            layout = sharding.describe(parts.state_shardings["params"])
            sharded = {k: v for k, v in layout.items() if "fsdp" in v}
            print(f"{name}: {len(sharded)} of {len(layout)} param leaves sharded over fsdp, e.g.")
            for k in list(sharded)[:5]:
                print(f"  {k}: {sharded[k]}")
            assert sharded, "nothing was sharded over fsdp"
    ref_loss, ref_params = results["1 device"]
    for name, (loss, params) in results.items():
        np.testing.assert_allclose(loss, ref_loss, rtol=1e-5, err_msg=name)
        for a, b in zip(jax.tree.leaves(params), jax.tree.leaves(ref_params)):
            np.testing.assert_allclose(a, b, rtol=1e-4, atol=1e-6, err_msg=name)
        print(f"{name}: loss {loss:.6f}")
    print("sharded step matches the single-device step")
    return 0


if __name__ == "__main__":
    sys.exit(main())

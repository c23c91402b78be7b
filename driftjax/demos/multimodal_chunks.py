"""Does the drifting objective transport a distribution? A small, honest check.

A tiny conditional generator f(z, c) -> (H, D) chunk is trained with `pdtd_loss` on a
synthetic, bimodal distribution of action chunks whose channels differ in scale by up to
1000x (like a robot's translation, rotation and gripper channels). Before and after
training we compare generated and true conditional samples with

* the energy distance on per-channel standardised coordinates (0 = same distribution),
* mode balance: the fraction of generated chunks nearest to mode A (truth: 0.5),
* precision: the fraction of generated chunks within tolerance of either true mode in
  every channel (truth: ~1.0).

Run it for all three geometries (the numbers land in docs/drifting.md):

    python -m driftjax.demos.multimodal_chunks --steps 1500 --out runs/demo
"""

from __future__ import annotations

import argparse
import json
import pathlib
import time

import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np
import optax

from driftjax.drifting import GEOMETRIES, pdtd_loss

HORIZON, DIMS, COND_DIMS = 8, 4, 2
# Channel scales: a large translation-like channel, a tiny rotation-like channel, a
# gripper-like +-1 channel and a small offset channel (max/min ratio 1000).
CHANNEL_SCALES = np.array([10.0, 0.01, 1.0, 0.1], np.float32)
NOISE = 0.05  # within-mode noise, relative to each channel's scale


def mode_means(cond: jax.Array) -> jax.Array:
    """Noise-free chunks of the two modes.

    Args:
      cond: (N, 2) conditions in [-1, 1].
    Returns:
      (N, 2, H, D) the chunk of mode A (index 0) and mode B (index 1) for each condition.
    """
    t = jnp.linspace(0.0, 1.0, HORIZON)[None, None, :]  # (1, 1, H)
    sign = jnp.array([1.0, -1.0])[None, :, None]  # mode A ramps up, mode B down
    c0, c1 = cond[:, 0, None, None], cond[:, 1, None, None]
    ramp = c0 + sign * t  # channel 0: direction of travel
    wave = jnp.sin(jnp.pi * (t + 0.5 * (1 - sign) / 2 + 0.3 * c1))  # channel 1: phase by mode
    switch = jnp.where(t > 0.5 + 0.25 * sign * 0.5 + 0.1 * c0, 1.0, -1.0)  # channel 2: grip time
    offset = c1 + 0.5 * sign + 0.0 * t  # channel 3: per-mode offset
    chunk = jnp.stack([ramp, wave, switch, offset], axis=-1)  # (N, 2, H, D)
    return chunk * CHANNEL_SCALES


def sample_data(key: jax.Array, cond: jax.Array, coupling: str = "joint") -> jax.Array:
    """True chunks (N, H, D) for conditions (N, 2).

    ``coupling="joint"``: one mode per chunk, shared by every channel (so a correct sample
    keeps its channels consistent); ``"independent"``: each channel picks its mode alone.
    Modes are equally likely.
    """
    k_mode, k_noise = jax.random.split(key)
    mode_shape = (cond.shape[0], 1) if coupling == "joint" else (cond.shape[0], DIMS)
    mode = jax.random.bernoulli(k_mode, 0.5, mode_shape).astype(jnp.int32)
    mode = jnp.broadcast_to(mode, (cond.shape[0], DIMS))  # (N, D)
    means = jnp.take_along_axis(mode_means(cond), mode[:, None, None, :], axis=1)[:, 0]
    noise = jax.random.normal(k_noise, means.shape) * NOISE * CHANNEL_SCALES
    return means + noise


class Generator(nn.Module):
    """f(z, c): (N, H*D) latent and (N, 2) condition -> (N, H, D) chunk."""

    width: int = 256

    @nn.compact
    def __call__(self, z: jax.Array, cond: jax.Array) -> jax.Array:
        h = jnp.concatenate([z, cond], axis=-1)
        for _ in range(3):
            h = nn.gelu(nn.Dense(self.width)(h))
        out = nn.Dense(HORIZON * DIMS)(h).reshape((-1, HORIZON, DIMS))
        # The network works in unit scale and a fixed output affine restores the raw channel
        # scales: the chunks the loss sees keep their 1000x range, so the drifting geometry
        # itself has to cope with it (no data normaliser hides it).
        return out * jnp.asarray(CHANNEL_SCALES)


def _rounded(x) -> list[float]:
    return [round(float(v), 3) for v in np.asarray(x)]


def evaluate(params, model: Generator, key: jax.Array, coupling: str, num_cond=64, per_cond=64):
    """Energy distance (standardised), mode balance and precision of generated chunks.

    Returns a dict of floats: ``energy_distance`` (joint, per-channel standardised),
    ``precision`` (fraction of chunks a true sample could be: within tolerance of a mode in
    every channel, the same mode for all channels under joint coupling),
    ``channel_precision`` (D,) per-channel marginal precision, ``mode_A_fraction`` (D,).
    """
    k_c, k_z, k_d = jax.random.split(key, 3)
    cond = jax.random.uniform(k_c, (num_cond, COND_DIMS), minval=-1, maxval=1)
    cond_rep = jnp.repeat(cond, per_cond, axis=0)
    z = jax.random.normal(k_z, (num_cond * per_cond, HORIZON * DIMS))
    gen = model.apply(params, z, cond_rep)
    true = sample_data(k_d, cond_rep, coupling)
    scale = jnp.asarray(CHANNEL_SCALES)
    gen_s = (gen / scale).reshape(num_cond, per_cond, -1)
    true_s = (true / scale).reshape(num_cond, per_cond, -1)

    def pdist(a, b):
        return jnp.sqrt(jnp.maximum(jnp.sum((a[:, None] - b[None]) ** 2, -1), 1e-12)).mean()

    energy = jax.vmap(lambda g, t: 2 * pdist(g, t) - pdist(g, g) - pdist(t, t))(gen_s, true_s)
    means = mode_means(cond_rep) / scale  # (N, 2, H, D)
    per_mode = jnp.sqrt(jnp.mean((gen[:, None] / scale - means) ** 2, axis=2))  # (N, 2, D)
    near = per_mode < 4 * NOISE + 0.1  # (N, 2, D): channel d is a plausible sample of mode m
    if coupling == "joint":
        precise = jnp.any(jnp.all(near, axis=-1), axis=-1)
    else:
        precise = jnp.all(jnp.any(near, axis=1), axis=-1)
    return {
        "energy_distance": float(jnp.mean(energy)),
        "precision": float(jnp.mean(precise)),
        "channel_precision": _rounded(jnp.mean(jnp.any(near, axis=1), axis=0)),
        "mode_A_fraction": _rounded(jnp.mean(per_mode[:, 0] < per_mode[:, 1], axis=0)),
    }


def train(
    geometry: str, steps: int, seed: int, coupling: str = "joint", batch=64, siblings=8,
    lr=1e-3, log_every=0,
):
    """Trains one generator with the given drifting geometry; returns before/after metrics."""
    model = Generator()
    key = jax.random.PRNGKey(seed)
    k_init, k_eval, key = jax.random.split(key, 3)
    params = model.init(k_init, jnp.zeros((1, HORIZON * DIMS)), jnp.zeros((1, COND_DIMS)))
    opt = optax.adam(optax.cosine_decay_schedule(lr, steps, alpha=0.05))
    opt_state = opt.init(params)

    @jax.jit
    def step(params, opt_state, key):
        k_c, k_d, k_z = jax.random.split(key, 3)
        cond = jax.random.uniform(k_c, (batch, COND_DIMS), minval=-1, maxval=1)
        demo = sample_data(k_d, cond, coupling)
        z = jax.random.normal(k_z, (batch * siblings, HORIZON * DIMS))

        def loss_fn(p):
            gen = model.apply(p, z, jnp.repeat(cond, siblings, axis=0))
            gen = gen.reshape(batch, siblings, HORIZON, DIMS)
            return pdtd_loss(gen, demo, geometry=geometry)

        (loss, metrics), grads = jax.value_and_grad(loss_fn, has_aux=True)(params)
        updates, opt_state = opt.update(grads, opt_state, params)
        return optax.apply_updates(params, updates), opt_state, loss, metrics

    before = evaluate(params, model, k_eval, coupling)
    start = time.perf_counter()
    for i in range(steps):
        key, k = jax.random.split(key)
        params, opt_state, loss, metrics = step(params, opt_state, k)
        if log_every and (i + 1) % log_every == 0:
            energy = float(metrics["drift_energy/rho=0.05"])
            print(f"  [{geometry}] step {i + 1:5d}  loss {float(loss):.3f}  energy(0.05) {energy:.4g}")
    seconds = time.perf_counter() - start
    after = evaluate(params, model, k_eval, coupling)
    return {"before": before, "after": after, "train_seconds": seconds}


def main(argv=None) -> dict:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--steps", type=int, default=1500)
    parser.add_argument("--seeds", type=int, nargs="+", default=[0])
    parser.add_argument("--geometries", nargs="+", default=list(GEOMETRIES), choices=GEOMETRIES)
    parser.add_argument(
        "--couplings", nargs="+", default=["joint", "independent"], choices=["joint", "independent"]
    )
    parser.add_argument("--out", type=pathlib.Path, default=None, help="directory for results")
    parser.add_argument("--log-every", type=int, default=500)
    args = parser.parse_args(argv)

    results = {}
    for coupling in args.couplings:
        for geometry in args.geometries:
            for seed in args.seeds:
                print(f"training {geometry}, {coupling} modes, seed {seed}, {args.steps} steps")
                results[f"{coupling}/{geometry}/seed{seed}"] = train(
                    geometry, args.steps, seed, coupling, log_every=args.log_every
                )

    print(
        f"\n{'modes':12s} {'geometry':8s} {'seed':>4s} {'energy dist.':>12s} {'-> after':>9s} "
        f"{'precision':>9s}  per-channel precision   per-channel mode-A fraction"
    )
    for name, r in results.items():
        coupling, geometry, seed = name.split("/")
        a = r["after"]
        print(
            f"{coupling:12s} {geometry:8s} {seed[4:]:>4s} {r['before']['energy_distance']:12.3f} "
            f"{a['energy_distance']:9.3f} {a['precision']:9.3f}  {a['channel_precision']}  "
            f"{a['mode_A_fraction']}"
        )
    print("truth: energy distance 0, precision ~1, mode-A fraction 0.5 in every channel")
    if args.out is not None:
        args.out.mkdir(parents=True, exist_ok=True)
        payload = {
            "steps": args.steps,
            "device": jax.devices()[0].device_kind,
            "channel_scales": CHANNEL_SCALES.tolist(),
            "results": results,
        }
        (args.out / "multimodal_chunks.json").write_text(json.dumps(payload, indent=2))
        print(f"wrote {args.out / 'multimodal_chunks.json'}")
    return results


if __name__ == "__main__":
    main()

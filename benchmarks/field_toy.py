"""Does a drifting geometry keep a generator's spread when it cannot see the condition?

A controlled test of the collapse seen in the CPU learning study (docs/cpu_studies.md): PDTD's
siblings form a tight cluster on some action channels. Here there is no network and no
simulator, only the objective. Each condition's demonstrated chunk is (H, D) with channel
d's trajectory ``a + b * t_h`` (a, b ~ N(0, 1), t in [-1, 1]), exactly zero with probability
``--spike``. The generator sees the condition's (a, b) only on the first ``--observed``
channels (plus N(0, ``--obs-noise``^2) noise):

    x[i, g] = mu + W z[i, g] + MLP(z[i, g]) + C c_i,   z ~ N(0, I_{H*D})

(the MLP only with ``--hidden`` > 0). On the unobserved channels the best it can do is to
reproduce the demonstrations' *marginal* law; a generator that collapses there has turned
into a point estimate. With ``--data DIR`` the demonstrations are instead the normalized
chunks of a LeRobot dataset and the generator sees nothing of the condition. Every geometry
trains the same generator (same init, data and Adam steps) with
``driftjax.drifting.pdtd_loss``. The script prints, per channel, the sibling std against the
demonstrations' std and the PDTD field's demo distance ratio, and writes JSON with ``--out``.

    python benchmarks/field_toy.py [--spike 0.5] [--observed 0] [--hidden 256] [--out FILE]
    python benchmarks/field_toy.py --data DATASET [--norm-stats RUN/norm_stats.json] --hidden 256
"""

from __future__ import annotations

import argparse
import json
import pathlib
import sys
import time

import jax
import jax.numpy as jnp
import numpy as np
import optax

sys.path.insert(0, str(pathlib.Path(__file__).resolve().parents[1]))
from driftjax import drifting  # noqa: E402


def sample_conditions(key: jax.Array, batch: int, horizon: int, dims: int, spike: float = 0.0):
    """Demonstrated chunks (B, H, D) and their per-channel (a, b) coefficients (B, 2, D).

    With ``spike`` p > 0 each channel's trajectory is exactly zero with probability p (a point
    mass plus broad tails, like the translation and rotation deltas of the tabletop demos).
    """
    k_coeffs, k_spike = jax.random.split(key)
    coeffs = jax.random.normal(k_coeffs, (batch, 2, dims))
    if spike > 0:
        coeffs = coeffs * jax.random.bernoulli(k_spike, 1.0 - spike, (batch, 1, dims))
    t = jnp.linspace(-1.0, 1.0, horizon)
    demo = coeffs[:, :1, :] + coeffs[:, 1:, :] * t[None, :, None]
    return demo, coeffs


def load_demo_pool(data: pathlib.Path, norm_stats: pathlib.Path | None, horizon: int, count: int) -> np.ndarray:
    """(N, H, D) normalized demonstrated chunks of a LeRobot dataset (full-length chunks only)."""
    from driftjax.data import DataLoader, LeRobotDataset, NormStats

    stats = NormStats.from_json(json.loads(norm_stats.read_text())) if norm_stats else None
    # One pass at most, in random order; a short last batch is kept.
    loader = DataLoader(LeRobotDataset(data), batch_size=256, horizon=horizon, seed=0, image_size=8,
                        norm_stats=stats, prefetch=0, cache_images=False, drop_last=False, num_epochs=1)
    chunks, total = [], 0
    try:
        for batch in loader:
            dims = int(batch["dim_mask"][0].sum())
            full = batch["step_mask"].all(axis=1)
            chunks.append(batch["actions"][full][:, :, :dims])
            total += len(chunks[-1])
            if total >= count:
                break
    finally:
        loader.close()
    return np.concatenate(chunks)[:count]


def init_generator(key: jax.Array, horizon: int, dims: int, observed: int, init_scale: float, hidden: int):
    """Affine generator (noise std ``init_scale``, no conditioning at init), plus a residual
    ReLU MLP of the noise when ``hidden`` > 0 (so it can make non-Gaussian laws)."""
    size = horizon * dims
    k_w, k_1, k_2 = jax.random.split(key, 3)
    params = {
        "mu": jnp.zeros((size,)),
        "w": init_scale * jnp.eye(size) + 0.01 * jax.random.normal(k_w, (size, size)),
        "c": jnp.zeros((2 * observed, size)),
    }
    if hidden:
        params["mlp"] = {"w1": jax.random.normal(k_1, (size, hidden)) / np.sqrt(size), "b1": jnp.zeros((hidden,)),
                         "w2": 0.1 * jax.random.normal(k_2, (hidden, size)) / np.sqrt(hidden)}
    return params


def generate(params, noise: jax.Array, cond: jax.Array, horizon: int, dims: int):
    """(B, G, H*D) noise and (B, 2*observed) what the generator sees -> (B, G, H, D) chunks."""
    x = params["mu"] + noise @ params["w"].T + (cond @ params["c"])[:, None, :]
    if "mlp" in params:
        m = params["mlp"]
        x = x + jax.nn.relu(noise @ m["w1"] + m["b1"]) @ m["w2"]
    return x.reshape(*noise.shape[:2], horizon, dims)


def observe(key: jax.Array, coeffs: jax.Array, observed: int, obs_noise: float) -> jax.Array:
    """What the generator sees of a condition: observed channels' (a, b) plus N(0, obs_noise^2).

    With obs_noise s, an observed channel's conditional law given the view has per-step std
    sqrt((1 + t^2) s^2 / (1 + s^2)): the generator can condition only partly.
    """
    cond = coeffs[:, :, :observed].reshape(coeffs.shape[0], -1)
    return cond + obs_noise * jax.random.normal(key, cond.shape)


def make_sampler(args, pool: np.ndarray | None):
    """fn(key, batch) -> demo (B, H, D) and what the generator sees of each condition."""
    if pool is not None:  # real chunks; the generator sees nothing (unconditional)
        pool = jnp.asarray(pool)

        def sample(key, batch):
            demo = pool[jax.random.randint(key, (batch,), 0, pool.shape[0])]
            return demo, jnp.zeros((batch, 0))
        return sample

    def sample(key, batch):
        k_demo, k_obs = jax.random.split(key)
        demo, coeffs = sample_conditions(k_demo, batch, args.horizon, args.dims, args.spike)
        return demo, observe(k_obs, coeffs, args.observed, args.obs_noise)
    return sample


def run(geometry: str, args, pool: np.ndarray | None) -> dict:
    """Trains the generator with one geometry; returns its trace and final statistics."""
    horizon, dims = args.horizon, args.dims
    observed = 0 if pool is not None else args.observed
    sample = make_sampler(args, pool)
    key = jax.random.PRNGKey(args.seed)
    params = init_generator(key, horizon, dims, observed, args.init_scale, args.hidden)
    tx = optax.adam(args.lr)
    opt_state = tx.init(params)

    def loss_fn(p, noise, demo, cond):
        x = generate(p, noise, cond, horizon, dims)
        return drifting.pdtd_loss(x, demo, geometry=geometry)

    @jax.jit
    def step(p, s, k):
        k_demo, k_noise = jax.random.split(k)
        demo, cond = sample(k_demo, args.batch)
        noise = jax.random.normal(k_noise, (args.batch, args.siblings, horizon * dims))
        (loss, metrics), grads = jax.value_and_grad(loss_fn, has_aux=True)(p, noise, demo, cond)
        updates, s = tx.update(grads, s, p)
        return optax.apply_updates(p, updates), s, loss, metrics["demo_distance_ratio"]

    trace = []
    for i in range(args.steps):
        params, opt_state, loss, ratio = step(params, opt_state, jax.random.fold_in(key, i + 1))
        if (i + 1) % max(args.steps // 10, 1) == 0:
            trace.append({"step": i + 1, "loss": float(loss), "demo_distance_ratio": float(ratio)})
    return {"geometry": geometry, "trace": trace, **evaluate(params, args, sample, observed)}


def evaluate(params, args, sample, observed: int) -> dict:
    """Per channel, on 512 fresh conditions: sibling std (over G) against the demos' std
    (over conditions, per step, averaged over steps), the sibling mean's error, and the
    PDTD field's demo distance ratio; plus summaries per channel kind."""
    horizon, dims = args.horizon, args.dims
    k_demo, k_noise = jax.random.split(jax.random.PRNGKey(args.seed + 1000))
    demo, cond = sample(k_demo, 512)
    noise = jax.random.normal(k_noise, (512, args.siblings, horizon * dims))
    x = np.asarray(generate(params, noise, cond, horizon, dims))
    sibling_std = x.std(axis=1).mean(axis=(0, 1))  # (D,)
    demo_std = np.asarray(demo).std(axis=0).mean(axis=0)  # (D,) marginal std
    mean_error = np.abs(x.mean(axis=1) - np.asarray(demo)).mean(axis=(0, 1))  # (D,)
    ratios = {g: np.asarray(drifting.pdtd_loss(jnp.asarray(x), demo, geometry=g)[1]["demo_distance_ratio_per_group"])
              for g in ("pdtd", "chunk")}
    out = {"per_channel": {"sibling_std": sibling_std.tolist(), "demo_marginal_std": demo_std.tolist(),
                           "sibling_mean_error": mean_error.tolist(),
                           "pdtd_demo_distance_ratio": ratios["pdtd"].tolist()},
           "chunk_demo_distance_ratio": float(ratios["chunk"][0])}
    for name, channels in (("observed", slice(0, observed)), ("unobserved", slice(observed, dims))):
        if channels.start == channels.stop:
            continue
        shrink = 1.0 if name == "unobserved" else args.obs_noise / np.sqrt(1 + args.obs_noise**2)
        out[name] = {
            "sibling_std": float(sibling_std[channels].mean()),
            "demo_marginal_std": float(demo_std[channels].mean()),
            "demo_conditional_std": float(demo_std[channels].mean()) * shrink,
            "sibling_mean_error": float(mean_error[channels].mean()),
            "pdtd_demo_distance_ratio": float(ratios["pdtd"][channels].mean()),
        }
    return out


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--geometries", default="pdtd,chunk,step")
    parser.add_argument("--steps", type=int, default=3000)
    parser.add_argument("--batch", type=int, default=64)
    parser.add_argument("--siblings", type=int, default=8)
    parser.add_argument("--horizon", type=int, default=10)
    parser.add_argument("--dims", type=int, default=7)
    parser.add_argument("--observed", type=int, default=None,
                        help="channels whose (a, b) the generator sees (default 3; none with --data)")
    parser.add_argument("--spike", type=float, default=0.0,
                        help="probability that a channel's demonstrated trajectory is exactly zero")
    parser.add_argument("--obs-noise", type=float, default=0.0,
                        help="std of the noise on what the generator sees of observed channels")
    parser.add_argument("--init-scale", type=float, default=1.0, help="generator's noise std at init")
    parser.add_argument("--lr", type=float, default=3e-3)
    parser.add_argument("--hidden", type=int, default=0, help="width of the generator's noise MLP (0: affine)")
    parser.add_argument("--data", type=pathlib.Path, default=None,
                        help="LeRobot dataset: draw real demonstrated chunks (unconditional generator)")
    parser.add_argument("--norm-stats", type=pathlib.Path, default=None,
                        help="norm stats JSON for --data (default: computed from the dataset)")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--out", type=pathlib.Path, default=None)
    args = parser.parse_args()
    if args.data and (args.observed or args.spike or args.obs_noise):
        parser.error("--data: the generator sees nothing of the condition; drop --observed, --spike, --obs-noise")
    args.observed = 3 if args.observed is None else args.observed
    if not 0 <= args.observed <= args.dims:
        parser.error(f"--observed must be in [0, {args.dims}]")
    if not 0.0 <= args.spike < 1.0 or args.obs_noise < 0:
        parser.error("--spike must be in [0, 1) and --obs-noise >= 0")
    unknown = set(args.geometries.split(",")) - set(drifting.GEOMETRIES)
    if unknown:
        parser.error(f"unknown geometries {sorted(unknown)}; choose from {drifting.GEOMETRIES}")

    pool = None
    if args.data:
        pool = load_demo_pool(args.data, args.norm_stats, args.horizon, 8192)
        args.dims = pool.shape[-1]
        print(f"{len(pool)} demonstrated chunks of {args.data}, {args.dims} channels")
    results = []
    for geometry in args.geometries.split(","):
        start = time.time()
        result = run(geometry, args, pool)
        result["seconds"] = round(time.time() - start, 1)
        results.append(result)
        for kind in ("observed", "unobserved"):
            if kind in result:
                r = result[kind]
                print(f"{geometry:6s} {kind:10s} sibling std {r['sibling_std']:.3f} "
                      f"(demo marginal {r['demo_marginal_std']:.3f}, conditional {r['demo_conditional_std']:.3f})  "
                      f"mean error {r['sibling_mean_error']:.3f}")
        per = result["per_channel"]
        print(f"{geometry:6s} per channel: sibling std / demo std "
              + " ".join(f"{a:.2f}/{b:.2f}" for a, b in zip(per["sibling_std"], per["demo_marginal_std"]))
              + "  pdtd ratio " + " ".join(f"{r:.2f}" for r in per["pdtd_demo_distance_ratio"])
              + f"  chunk ratio {result['chunk_demo_distance_ratio']:.2f}  ({result['seconds']} s)")
    if args.out:
        args.out.parent.mkdir(parents=True, exist_ok=True)
        args.out.write_text(json.dumps({"args": {k: str(v) for k, v in vars(args).items()},
                                        "results": results}, indent=1))
        print(f"wrote {args.out}")


if __name__ == "__main__":
    main()

"""A slow, independent float64 NumPy implementation of the drifting loss, from the equations.

Written as explicit loops over groups, samples and temperatures (paper Eqs. 27-35 with the
public reference implementation's constants), sharing no code with `driftjax.drifting`.
The gradient follows from the stop-gradient structure: the target is a constant, so
d/dx of mean((x/eta - target)^2) = 2 (x/eta - target) / (eta * N) = -2 V / (eta * N).
"""

from __future__ import annotations

import numpy as np


def _groups(geometry: str, horizon: int, dims: int) -> list[list[tuple[int, int]]]:
    if geometry == "pdtd":
        return [[(h, d) for h in range(horizon)] for d in range(dims)]
    if geometry == "chunk":
        return [[(h, d) for h in range(horizon) for d in range(dims)]]
    if geometry == "step":
        return [[(h, d) for d in range(dims)] for h in range(horizon)]
    raise ValueError(geometry)


def _softmax(z: np.ndarray, axis: int) -> np.ndarray:
    z = z - z.max(axis=axis, keepdims=True)
    e = np.exp(z)
    return e / e.sum(axis=axis, keepdims=True)


def reference_loss_and_grad(
    generated, demo, dim_mask=None, step_mask=None, geometry="pdtd", temperatures=(0.02, 0.05, 0.2)
):
    """Returns (loss, grad wrt generated, per-group rulers (NaN for empty groups))."""
    x_all = np.asarray(generated, np.float64)
    y_all = np.asarray(demo, np.float64)
    batch, sibs, horizon, dims = x_all.shape
    dm = np.ones((batch, dims), bool) if dim_mask is None else np.asarray(dim_mask, bool)
    sm = np.ones((batch, horizon), bool) if step_mask is None else np.asarray(step_mask, bool)
    mask = sm[:, :, None] & dm[:, None, :]
    total_valid = sibs * mask.sum()

    sq_error_sum = 0.0
    grad = np.zeros_like(x_all)
    rulers = []
    for coords in _groups(geometry, horizon, dims):
        valid_coords = [[c for c in coords if mask[i][c]] for i in range(batch)]
        samples = [i for i in range(batch) if valid_coords[i]]
        if not samples:
            rulers.append(np.nan)
            continue
        # Distances from each sibling to each reference of its own condition.
        dist = {}
        for i in samples:
            idx = tuple(np.array(valid_coords[i]).T)
            xs = x_all[i][(slice(None),) + idx]  # (G, S_i)
            refs = np.concatenate([xs, y_all[i][idx][None]], axis=0)  # (G+1, S_i)
            d = np.zeros((sibs, sibs + 1))
            for g in range(sibs):
                for u in range(sibs + 1):
                    d[g, u] = np.sqrt(max(np.sum((xs[g] - refs[u]) ** 2), 1e-8))
            dist[i] = (d, xs, refs, idx)
        ruler = np.mean([dist[i][0].mean() for i in samples])
        rulers.append(ruler)
        mean_count = np.mean([len(valid_coords[i]) for i in samples])
        eta = max(ruler / np.sqrt(mean_count), 1e-3)

        forces = {rho: {} for rho in temperatures}
        for rho in temperatures:
            for i in samples:
                d, xs, refs, _ = dist[i]
                delta = d / max(ruler, 1e-3)
                for g in range(sibs):
                    delta[g, g] += 100.0
                logits = -delta / rho
                w = np.sqrt(np.maximum(_softmax(logits, 1) * _softmax(logits, 0), 1e-6))
                alpha = np.zeros_like(w)
                for g in range(sibs):
                    mass_neg = w[g, :sibs].sum()
                    mass_pos = w[g, sibs:].sum()
                    alpha[g, :sibs] = -w[g, :sibs] * mass_pos
                    alpha[g, sibs] = w[g, sibs] * mass_neg
                f = np.zeros_like(xs)
                for g in range(sibs):
                    for u in range(sibs + 1):
                        f[g] += alpha[g, u] * (refs[u] / eta - xs[g] / eta)
                forces[rho][i] = f
        field = {i: np.zeros_like(dist[i][1]) for i in samples}
        for rho in temperatures:
            num = sum(forces[rho][i].size for i in samples)
            rms = np.sqrt(sum(np.sum(forces[rho][i] ** 2) for i in samples) / num)
            for i in samples:
                field[i] += forces[rho][i] / max(rms, 1e-8)
        for i in samples:
            idx = dist[i][3]
            sq_error_sum += np.sum(field[i] ** 2)
            grad[i][(slice(None),) + idx] = -2.0 * field[i] / (eta * total_valid)
    loss = sq_error_sum / max(total_valid, 1)
    return loss, grad, np.array(rulers)

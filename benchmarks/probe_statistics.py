"""The closed-loop probe's statistics: pure functions of what a rollout executed.

`closed_loop_probe.py` records each episode's executed actions, its distance to the named
object and when each outcome first held; the functions here turn those arrays into a
report's figures (jumps at chunk seams, gripper switches, reach, contact at the object, the
instruction swap's distances), and `demonstration_reference` measures a dataset's
demonstrations the same way. No simulator and no model: each is tested on hand-made arrays
(tests/test_closed_loop_probe.py).
"""

from __future__ import annotations

import numpy as np

# Channel groups of the 7-d action: end-effector translation, rotation, gripper.
GROUPS = {"translation": slice(0, 3), "rotation": slice(3, 6), "gripper": slice(6, 7)}


def group_means(values: np.ndarray, weights: np.ndarray) -> dict[str, float | None]:
    """values (M, 7), weights (M,) -> per group the weighted mean of |values| (None if no weight)."""
    total = float(weights.sum())
    out = {}
    for name, sl in GROUPS.items():
        out[name] = None if total == 0 else float((np.abs(values[:, sl]).mean(axis=1) * weights).sum() / total)
    return out


GRIP_BAND = 0.5  # |command| beyond which the gripper counts as commanded open (< 0) or closed (> 0)


def gripper_crossings(grip: np.ndarray, live: np.ndarray) -> np.ndarray:
    """(N, T) gripper commands in [-1, 1], (N, T) live mask -> (N, T) int8: +1 at each live step
    whose command crosses from open (< -GRIP_BAND) to closed (> +GRIP_BAND), -1 back, 0
    otherwise (a hysteresis: noise around one side, or wavering inside the band, never counts;
    the first command outside the band sets the side and is no crossing)."""
    n, t = grip.shape
    side = np.zeros(n, np.int8)  # 0 until the first command outside the band
    events = np.zeros((n, t), np.int8)
    for i in range(t):
        now = np.where(grip[:, i] > GRIP_BAND, 1, np.where(grip[:, i] < -GRIP_BAND, -1, 0)).astype(np.int8)
        now = np.where(live[:, i], now, 0)
        events[:, i] = np.where((now != 0) & (side != 0) & (now != side), now, 0)
        side = np.where(now != 0, now, side)
    return events


def gripper_switches(grip: np.ndarray, live: np.ndarray) -> np.ndarray:
    """(N, T) gripper commands, (N, T) live mask -> (N,) int: `gripper_crossings` either way."""
    return (gripper_crossings(grip, live) != 0).sum(axis=1)


def jump_statistics(actions: np.ndarray, live: np.ndarray, replan_steps: int) -> dict:
    """Executed-action jumps at chunk boundaries and within chunks.

    Args:
      actions: (N, T, 7) executed actions (episode n's step t).
      live: (N, T) bool, the steps each episode was still running (a jump counts when both
        of its steps were).
      replan_steps: R; a new chunk starts at every step t with t % R == 0.
    Returns:
      {"within", "boundary", "ratio"}: each per group of ``GROUPS``; "ratio" is
      boundary / within (None where either is missing or within is 0), and
      "gripper_switches_per_episode": `gripper_switches` over the live steps, mean per episode.
    """
    actions, live = np.asarray(actions, np.float64), np.asarray(live, bool)
    n, t = live.shape
    diffs = (actions[:, 1:] - actions[:, :-1]).reshape(-1, actions.shape[-1])  # jump into step 1..T-1
    both = (live[:, 1:] & live[:, :-1]).reshape(-1)
    boundary = np.broadcast_to(np.arange(1, t) % replan_steps == 0, (n, t - 1)).reshape(-1)
    within = group_means(diffs, (both & ~boundary).astype(np.float64))
    at_boundary = group_means(diffs, (both & boundary).astype(np.float64))
    ratio = {k: (None if at_boundary[k] is None or not within[k] else at_boundary[k] / within[k]) for k in GROUPS}
    switches = gripper_switches(actions[..., 6], live)
    return {"within": within, "boundary": at_boundary, "ratio": ratio,
            "gripper_switches_per_episode": float(switches.mean()) if n else 0.0}


def demonstration_reference(root) -> dict:
    """The same figures for a LeRobot dataset's demonstrations (actions under ``"actions"``):
    every step-to-step jump counts as "within" (a demonstrator has no chunks), and the
    gripper switches per episode; what a policy that moves like its demos would show."""
    from driftjax.data.lerobot import LeRobotDataset  # noqa: PLC0415

    ds = LeRobotDataset(root, keys=["actions"])
    actions = ds.numeric("actions")
    diffs, switches = [], []
    for ep in ds.episodes:
        a = np.asarray(actions[ep.start: ep.start + ep.length], np.float64)
        diffs.append(a[1:, :7] - a[:-1, :7])
        switches.append(gripper_switches(a[None, :, 6], np.ones((1, len(a)), bool))[0])
    diffs = np.concatenate(diffs)
    return {"benchmark": "closed_loop_probe", "demonstrations": str(root), "episodes": ds.num_episodes,
            "jumps": {"within": group_means(diffs, np.ones(len(diffs))),
                      "gripper_switches_per_episode": float(np.mean(switches))}}


REACH_M = (0.03, 0.05)  # closest-approach thresholds reported, metres (a cube is 4 cm across)
GRASP_M, APPROACH_M = REACH_M  # a close within GRASP_M is at the object; APPROACH_M bounds the approach


def reach_statistics(min_target: np.ndarray, min_other: np.ndarray) -> dict:
    """Per-episode closest approaches (N,) in metres (``min_other`` inf where the scene has
    no other movable object) -> median to the named object, the fraction of episodes within
    each of ``REACH_M`` of it, the fraction that came closer to another object than to it,
    and "closest_m": each episode's closest approach to it, so other outcomes can be split by
    it (`contact_table`'s moved without reaching)."""
    min_target, min_other = np.asarray(min_target, np.float64), np.asarray(min_other, np.float64)
    return {"median_m": float(np.median(min_target)),
            "within": {f"{r:g}": float((min_target <= r).mean()) for r in REACH_M},
            "closer_to_other": float((min_other < min_target).mean()),
            "closest_m": min_target.tolist()}


def contact_statistics(grip: np.ndarray, live: np.ndarray, distance: np.ndarray, min_target: np.ndarray,
                       first_raised: np.ndarray) -> dict:
    """What happens at the named object (see the module doc's **contact**).

    Args:
      grip: (N, T) executed gripper commands in [-1, 1].
      live: (N, T) bool, the steps each episode was still running.
      distance: (N, T) end effector to the named object when each step's command was
        issued, metres.
      min_target: (N,) closest approach while live (`reach_statistics`'), metres.
      first_raised: (N,) control steps run when the named object was first raised, -1 never
        (`ProbeRollout.first_step`'s ``raised`` column).
    Returns:
      {"reached": episodes within GRASP_M, "raised_of_reached": the fraction of those that
      raised it (None if none reached), "closes_per_episode", "closes_at_object": the fraction
      of open-to-closed crossings issued within GRASP_M (None if none), "approach_steps": live
      steps within APPROACH_M before the first raise, per episode, "approach_command": of
      those steps the fractions commanded {"open", "between", "closed"} (None if none)}.
    """
    grip, live, distance = np.asarray(grip, np.float64), np.asarray(live, bool), np.asarray(distance, np.float64)
    n, t = live.shape
    reached = np.asarray(min_target) <= GRASP_M
    raised = np.asarray(first_raised) > 0
    closes = gripper_crossings(grip, live) > 0
    before_raise = np.where(raised[:, None], np.arange(t)[None] < np.asarray(first_raised)[:, None], True)
    approach = live & before_raise & (distance <= APPROACH_M)
    sides = {"open": grip < -GRIP_BAND, "between": np.abs(grip) <= GRIP_BAND, "closed": grip > GRIP_BAND}
    return {"reached": int(reached.sum()),
            "raised_of_reached": float((raised & reached).sum() / reached.sum()) if reached.any() else None,
            "closes_per_episode": float(closes.sum() / n) if n else 0.0,
            "closes_at_object": float((closes & (distance <= GRASP_M)).sum() / closes.sum()) if closes.any() else None,
            "approach_steps": float(approach.sum() / n) if n else 0.0,
            "approach_command": ({k: float((v & approach).sum() / approach.sum()) for k, v in sides.items()}
                                 if approach.any() else None)}


# Episode-time bins (control steps) of the closed-loop instruction swap: the first chunk, drawn
# in a state like the demonstrations' first, and later ones, in states of the policy's making.
SWAP_BINS = ((0, 1), (1, 50), (50, 150), (150, 10**9))
SWAP_BIN_LABELS = tuple(f"{lo}-{hi}" if hi < 10**9 else f"{lo}-" for lo, hi in SWAP_BINS)  # report keys


def swap_statistics(swap: list) -> dict:
    """`ProbeRollout.swap` -> per ``SWAP_BINS`` bin ("t0-t1"): per group the mean
    |chunk - swapped chunk| (action units: the [-1, 1] commands) and the number of chunks compared."""
    out = {}
    for (lo, hi), label in zip(SWAP_BINS, SWAP_BIN_LABELS):
        rows = [r for t, r in swap if lo <= t < hi]
        rows = np.concatenate(rows) if rows else np.zeros((0, 7))
        out[label] = {"chunks": int(len(rows)), **group_means(rows, np.ones(len(rows)))}
    return out


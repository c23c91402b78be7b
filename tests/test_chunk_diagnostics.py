"""benchmarks/chunk_diagnostics.py: the per-channel statistics behave as documented."""

import numpy as np
import pytest

from tests.benchmark_scripts import load_benchmark

cd = load_benchmark("chunk_diagnostics")


def _demo(rng, b=32, h=10, d=4):
    # Conditions differ by a per-condition offset per channel (a conditional mode), at least
    # 10 / (b - 1) apart, plus a little noise along the chunk.
    offsets = np.stack([rng.permutation(np.linspace(-5, 5, b)) for _ in range(d)], axis=-1)
    return offsets[:, None, :] + 0.01 * rng.normal(size=(b, h, d))


def test_a_perfect_generator_hits_the_demo_and_a_blind_one_does_not():
    rng = np.random.default_rng(0)
    demo = _demo(rng)
    mask = np.ones(demo.shape[:2], bool)
    perfect = np.repeat(demo[:, None], 8, axis=1)
    s = cd.chunk_statistics(perfect, demo, mask, 4, rng)
    assert np.allclose(s["sibling_mean_error"], 0) and np.allclose(s["nearest_sibling"], 0)
    assert np.allclose(s["sibling_spread"], 0)
    assert all(o > 0.3 for o in s["nearest_other_demo"])  # other conditions' demos are far
    # A generator that ignores the condition: samples of the marginal (other conditions' demos).
    blind = demo[rng.integers(0, len(demo), size=(len(demo), 8))]
    s = cd.chunk_statistics(blind, demo, mask, 4, rng)
    assert np.allclose(s["nearest_sibling"], s["nearest_other_demo"], rtol=0.5)
    assert all(e > 0.5 * u for e, u in zip(s["sibling_mean_error"], s["unconditional"]))


def test_padded_steps_and_channels_do_not_count():
    rng = np.random.default_rng(1)
    demo = _demo(rng, d=6)
    mask = np.ones(demo.shape[:2], bool)
    mask[:, 6:] = False
    gen = np.repeat(demo[:, None], 4, axis=1)
    gen[:, :, 6:] = np.nan  # past the episode end: anything
    gen[..., 4:] = 1e6  # channels beyond `dims`
    s = cd.chunk_statistics(gen, demo, mask, 4, rng)
    assert len(s["nearest_sibling"]) == 4
    assert np.allclose(s["nearest_sibling"], 0) and np.allclose(s["sibling_mean_error"], 0)


def test_the_whole_chunk_nearest_sibling_tells_mixed_channels_from_coupled_ones():
    rng = np.random.default_rng(7)
    # two modes coupled across channels: both up (+1, +1) or both down (-1, -1)
    sign = np.where(rng.random(40) < 0.5, 1.0, -1.0)
    demo = np.repeat(sign[:, None, None], 2, axis=2) * np.ones((40, 5, 2))
    mask = np.ones((40, 5), bool)
    coupled = np.stack([np.ones((40, 5, 2)), -np.ones((40, 5, 2))], axis=1)  # (B, G=2, H, D)
    mixed = coupled * np.array([1.0, -1.0])  # (+1, -1) and (-1, +1): each channel's modes, never both
    c, m = cd.chunk_statistics(coupled, demo, mask, 2, rng), cd.chunk_statistics(mixed, demo, mask, 2, rng)
    assert np.allclose(c["nearest_sibling"], 0) and np.allclose(m["nearest_sibling"], 0)  # per channel alike
    assert c["nearest_sibling_chunk"] == pytest.approx(0.0)
    assert m["nearest_sibling_chunk"] == pytest.approx(1.0)  # one channel of two off by 2 in every sibling
    assert m["nearest_sibling_chunk"] >= np.mean(m["nearest_sibling"])


def test_unconditional_is_the_mean_absolute_deviation():
    rng = np.random.default_rng(2)
    demo = rng.normal(size=(50, 5, 2))
    s = cd.chunk_statistics(np.repeat(demo[:, None], 2, 1), demo, np.ones((50, 5), bool), 2, rng)
    want = np.abs(demo - demo.mean(axis=(0, 1))).mean(axis=(0, 1))
    assert s["unconditional"] == pytest.approx(want.tolist())


def test_the_amplitude_ratio_tells_a_damped_generator_from_a_faithful_one():
    rng = np.random.default_rng(3)
    demo = _demo(rng)
    mask = np.ones(demo.shape[:2], bool)
    mask[:, 8:] = False  # padded steps, filled with junk below, must not count
    centre = demo[:, :8].mean(axis=(0, 1))
    faithful = np.repeat(demo[:, None], 4, axis=1)
    damped = centre + 0.5 * (faithful - centre)  # every action halfway to the average one
    faithful[:, :, 8:] = damped[:, :, 8:] = 1e6
    assert cd.chunk_statistics(faithful, demo, mask, 4, rng)["amplitude_ratio"] == pytest.approx([1.0] * 4)
    assert cd.chunk_statistics(damped, demo, mask, 4, rng)["amplitude_ratio"] == pytest.approx([0.5] * 4)


def test_instruction_partners_always_carry_a_different_instruction():
    prompts = ["open the drawer"] * 3 + ["push the plate"] * 2 + ["stack the bowls"]
    partners = cd.instruction_partners(prompts, np.random.default_rng(0))
    assert all(prompts[j] != p for p, j in zip(prompts, partners))
    assert (cd.instruction_partners(["one task"] * 4, np.random.default_rng(0)) == -1).all()


def test_the_instruction_swap_tells_a_policy_that_reads_its_instruction_from_one_that_does_not():
    rng = np.random.default_rng(5)
    demo = _demo(rng)
    mask = np.ones(demo.shape[:2], bool)
    mask[:, 7:] = False
    unconditional = cd.chunk_statistics(np.repeat(demo[:, None], 2, axis=1), demo, mask, 4, rng)["unconditional"]
    partners = np.roll(np.arange(len(demo)), 1)
    reader = np.repeat(demo[:, None], 4, axis=1)  # follows the instruction: the partner's demo once swapped
    swapped = reader[partners].copy()
    reader[:, :, 7:] = swapped[:, :, 7:] = np.nan  # past the episode end: anything
    s = cd.instruction_swap_statistics(reader, swapped, demo, mask, 4, unconditional)
    assert s["conditions"] == len(demo)
    assert np.allclose(s["error_true"], 0) and all(e > 0.3 for e in s["error_swapped"])
    assert all(e > 0.5 for e in s["effect"])  # moves as far as the demos differ, >= the unconditional
    s = cd.instruction_swap_statistics(reader, reader, demo, mask, 4, unconditional)  # ignores it
    assert np.allclose(s["effect"], 0) and np.allclose(s["error_swapped"], s["error_true"])


def test_the_flow_time_profile_tells_a_time_blind_velocity_from_one_that_uses_its_time():
    import jax
    import jax.numpy as jnp

    from driftjax import models as M
    from driftjax.objectives import common
    from tests.test_models import CFG, make_batch

    params = M.init_params(CFG, jax.random.key(0), method="flow")
    batch = make_batch(CFG, jax.random.key(1))
    mask = common.coord_mask(batch, batch["actions"].shape)
    key = jax.random.key(2)
    # Fresh params: every adaRMS modulation kernel is zero (openpi's init), so the network
    # ignores t and feeding t = 1 changes nothing at any time.
    blind = cd.flow_time_profile(params, CFG, batch["obs"], batch["actions"], mask, key)
    assert blind["t"] == list(cd.FLOW_TIMES)
    np.testing.assert_allclose(blind["mse"], blind["mse_fed_t1"], rtol=1e-6)
    # Give the modulations weight: now the time input matters, except where t is 1 anyway.
    noisy = jax.tree_util.tree_map_with_path(
        lambda path, x: x + 0.5 * jax.random.normal(jax.random.key(3), x.shape)
        if "kernel" in jax.tree_util.keystr(path) and "norm" in jax.tree_util.keystr(path) else x, params)
    seeing = cd.flow_time_profile(noisy, CFG, batch["obs"], batch["actions"], mask, key)
    gaps = np.abs(np.subtract(seeing["mse"], seeing["mse_fed_t1"]))
    assert gaps[-1] < 1e-6 * seeing["mse"][-1] and all(gaps[:-1] > 1e-4 * np.array(seeing["mse"][:-1]))
    assert all(np.isfinite(seeing["mse"])) and seeing["mse"] != blind["mse"]


def test_an_out_that_is_a_directory_fails_before_the_diagnosis(tmp_path, monkeypatch):
    monkeypatch.setattr(cd, "diagnose", lambda *a, **k: pytest.fail("diagnosed despite a bad --out"))
    with pytest.raises(SystemExit):
        cd.main(["--checkpoint", "run", "--out", str(tmp_path)])


def test_frames_parse_as_a_half_open_window_and_malformed_ones_fail():
    assert cd.parse_frames("0:1") == (0, 1)
    assert cd.parse_frames("150:") == (150, None)
    for bad in ("5", "3:3", "4:2", "-1:2", "a:b", ":"):
        with pytest.raises(ValueError, match="START:STOP"):
            cd.parse_frames(bad)


def test_rows_in_frames_come_only_from_the_window_and_never_repeat():
    frame_index = np.concatenate([np.arange(n) for n in (40, 60, 200, 90)])  # four episodes
    rng = np.random.default_rng(0)
    first = cd.rows_in_frames(frame_index, (0, 1), 4, rng)
    assert sorted(frame_index[first]) == [0, 0, 0, 0] and len(set(first)) == 4
    late = cd.rows_in_frames(frame_index, (150, None), 30, rng)
    assert (frame_index[late] >= 150).all() and len(set(late)) == 30
    middle = cd.rows_in_frames(frame_index, (1, 50), 100, rng)
    assert ((frame_index[middle] >= 1) & (frame_index[middle] < 50)).all()
    with pytest.raises(cd.FrameWindowError, match="only 4 frames"):
        cd.rows_in_frames(frame_index, (0, 1), 5, rng)


def test_a_frame_window_restricts_the_diagnosed_conditions(tiny_run, monkeypatch):
    from driftjax.data.loader import DataLoader

    seen = []
    make_batch = DataLoader.make_batch

    def recording(self, rows):
        batch = make_batch(self, rows)
        seen.append(batch["frame_index"])
        return batch

    monkeypatch.setattr(DataLoader, "make_batch", recording)
    result = cd.diagnose(tiny_run, None, batch=4, siblings=2, seed=0, frames=(0, 1))
    assert result["frames"] == [0, 1] and result["batch"] == 4
    assert len(seen) == 1 and (seen[0] == 0).all() and len(seen[0]) == 4  # the four episodes' first frames
    with pytest.raises(ValueError, match="only 4 frames"):
        cd.diagnose(tiny_run, None, batch=5, siblings=2, seed=0, frames=(0, 1))


def test_ratios_are_undefined_on_a_channel_the_demonstrations_hold_still():
    rng = np.random.default_rng(3)
    demo = _demo(rng)
    demo[..., 3] = 0.25  # e.g. the gripper on the episodes' first frames
    mask = np.ones(demo.shape[:2], bool)
    gen = np.repeat(demo[:, None], 4, axis=1) + 0.1 * rng.normal(size=(32, 4, 10, 4))
    s = cd.chunk_statistics(gen, demo, mask, 4, rng)
    assert s["amplitude_ratio"][3] is None and all(r > 0 for r in s["amplitude_ratio"][:3])
    swap = cd.instruction_swap_statistics(gen, gen[::-1], demo, mask, 4, s["unconditional"])
    assert swap["effect"][3] is None and swap["shift"][3] > 0  # the shift itself is still measured
    assert "—" in cd.format_table({"channels": list("abcd"), **s, "pdtd_energy": [[0.0]] * 4,
                                   "pdtd_demo_distance_ratio": [1.0] * 4, "pdtd_demo_weight": [[0.5]] * 4,
                                   "chunk_demo_distance_ratio": [1.0], "chunk_demo_weight": [[0.5]],
                                   "instruction_swap": swap})


def _swap_report(method, geometry, frames, shift, error_true=0.2):
    seven = lambda v: [v, v, v, 0.0, 0.0, 0.0, 0.0]  # noqa: E731 (only the translations are tabulated)
    return {"checkpoint": "run", "method": method, "geometry": geometry, "num_steps": 10 if method == "flow" else 1,
            "frames": frames, "unconditional": seven(0.5), "sibling_mean_error": seven(0.1),
            "instruction_swap": {"conditions": 8, "effect": seven(shift / 0.5), "shift": seven(shift),
                                 "error_true": seven(error_true), "error_swapped": seven(error_true + shift)}}


def test_the_swap_table_pools_seeds_per_policy_and_frame_window_in_episode_order():
    reports = [_swap_report("drift", "pdtd", [1, 50], 0.1), _swap_report("drift", "pdtd", [0, 1], 0.02),
               _swap_report("drift", "pdtd", [0, 1], 0.04), _swap_report("flow", None, None, 0.3),
               _swap_report("drift", "pdtd", [50, None], 0.2), {**_swap_report("flow", None, None, 0.3),
                                                                 "instruction_swap": None}]
    lines = cd.swap_table(reports).splitlines()[2:]
    assert [line.split(" | ")[:3] for line in lines] == [["| drift-pdtd", "0:1", "2"], ["| drift-pdtd", "1:50", "1"],
                                                        ["| drift-pdtd", "50:", "1"], ["| flow-10", "all", "1"]]
    cells = lines[0].rstrip(" |").split(" | ")
    assert cells[3] == "16" and cells[7] == "0.030 ± 0.014" and cells[8] == "0.060 ± 0.028"


def test_the_shipped_frame_window_table_is_the_reports_beside_it():
    import json
    import pathlib

    shipped = pathlib.Path(__file__).resolve().parents[1] / "docs" / "results" / "closed_loop_goal" / "offline_frames"
    reports = [json.loads(p.read_text()) for p in sorted(shipped.glob("*.json"))]
    assert len(reports) == 48  # four policies x three seeds x four windows ("all" and three of episode time)
    assert (shipped / "chunk_diagnostics.md").read_text() == cd.swap_table(reports) + "\n"
    first = [r for r in reports if r["frames"] == [0, 1]]
    assert len(first) == 12 and all(r["batch"] == 64 for r in first)


def test_the_gradient_shares_are_each_channels_part_of_the_whole(tiny_run):
    result = cd.diagnose(tiny_run, None, batch=4, siblings=2, seed=0)
    dims = len(result["channels"])
    for key in ("pdtd_grad_share", "chunk_grad_share"):
        assert len(result[key]) == dims and min(result[key]) >= 0 and sum(result[key]) == pytest.approx(1.0)
    assert len(result["pdtd_ruler"]) == dims and min(result["pdtd_ruler"]) > 0


@pytest.mark.parametrize("policy", ["pdtd", "pdtd-equalized", "chunk", "step", "flow"])
@pytest.mark.parametrize("seed", [42, 43])
def test_the_shipped_gradient_shares_say_what_results_md_reads_from_them(policy, seed):
    """docs/results.md, "Where PDTD's gradient goes": on goal checkpoints of both seeds,
    PDTD's gradient share per channel is its 1 / ruler^2 normalized (within 0.03); on the
    PDTD-trained policies `daz` takes more than half of it and `dz`, `day` under 2 %."""
    import json
    import pathlib

    shipped = pathlib.Path(__file__).resolve().parents[1] / "docs" / "results" / "pdtd_gradient_share"
    report = json.loads((shipped / f"{policy}-s{seed}.json").read_text())
    assert (report["step"], report["batch"], report["siblings"]) == (16000, 64, 16)
    assert report["method"] == ("flow" if policy == "flow" else "drift")
    ruler, share = np.asarray(report["pdtd_ruler"]), np.asarray(report["pdtd_grad_share"])
    np.testing.assert_allclose(share, ruler ** -2 / np.sum(ruler ** -2), atol=0.03)
    by_channel = dict(zip(report["channels"], share))
    if policy.startswith("pdtd"):  # trained with the paper's loss, or with every gradient equalized
        assert by_channel["daz"] > 0.5 and by_channel["dz"] < 0.02 and by_channel["day"] < 0.02
    else:
        assert max(share) < 0.5

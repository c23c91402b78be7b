"""The training job: configs, resumption after a kill, sharding, checkpoint and NaN safety."""

import dataclasses
import os
import pathlib
import re
import shutil
import signal
import subprocess
import sys
import time

import jax
import numpy as np
import pytest

from driftjax import checkpoint as ckpt_lib
from driftjax import configlib, inputs, models, train
from driftjax.data.synthetic import write_synthetic_dataset

ROOT = pathlib.Path(__file__).resolve().parents[1]


@pytest.fixture(scope="module")
def dataset(tmp_path_factory):
    return write_synthetic_dataset(
        tmp_path_factory.mktemp("data") / "synth", lengths=(30, 25, 40, 20), image_size=32
    )


def _train_cmd(dataset, run_dir, *extra):
    return [
        sys.executable, "-m", "driftjax.train", "--config", "tiny",
        f"--config.data.path={dataset}", f"--config.run_dir={run_dir}",
        "--config.train.progress=False", *extra,
    ]


def _run(cmd, **kw):
    return subprocess.run(cmd, cwd=ROOT, capture_output=True, text=True, timeout=900, **kw)


def _final_params(run_dir, step=None):
    meta = ckpt_lib.load_run_meta(run_dir, step)
    config = models.get_preset("tiny", **{k: meta["model_config"][k] for k in ("max_token_len", "action_horizon", "dtype")})
    shapes = jax.eval_shape(lambda k: models.init_params(config, k, method=meta["method"]), jax.random.key(0))
    ckpt = ckpt_lib.Checkpointer(run_dir)
    try:
        return ckpt.restore_params({"params": shapes, "ema_params": shapes}, step), meta
    finally:
        ckpt.close()


# ---------------------------------------------------------------------------------------
# Configs.


def test_config_names_paths_and_overrides():
    config, rest = configlib.parse_config_args(
        ["--config", "tiny", "--config.train.steps=7", "--config.drift.geometry", "chunk", "--resume"]
    )
    assert config.train.steps == 7 and config.drift.geometry == "chunk" and rest == ["--resume"]
    by_path, _ = configlib.parse_config_args(["--config", str(ROOT / "configs" / "tiny.py")])
    assert by_path.name == "tiny"
    libero, _ = configlib.parse_config_args(["--config", "libero.py", "--config.init.from=/x"])
    assert libero.model.preset == "pi05" and libero.drift.num_siblings == 8 and libero.init["from"] == "/x"


def test_the_time_embedding_is_smooth_for_meanflow_unless_asked_and_a_resume_keeps_it():
    """model.time_embedding "" resolves to smooth for meanflow (its target differentiates
    through the time inputs) and to openpi's pi05 otherwise; a run saved without the field
    was trained with pi05, and resuming it with another is an error, not a silent change."""
    def resolved(*overrides):
        config, _ = configlib.parse_config_args(["--config", "tiny", *overrides])
        return train.model_config_from(config)

    assert resolved("--config.method=meanflow").time_embedding == "smooth"
    assert resolved("--config.method=flow").time_embedding == "pi05"
    assert resolved("--config.method=drift").time_embedding == "pi05"
    assert resolved("--config.method=meanflow", "--config.model.time_embedding=pi05").time_embedding == "pi05"
    old_config, _ = configlib.parse_config_args(["--config", "tiny", "--config.method=meanflow"])
    with old_config.unlocked():
        del old_config.model["time_embedding"]  # a config file written before the field existed
    assert train.model_config_from(old_config).time_embedding == "smooth"
    meanflow = resolved("--config.method=meanflow")
    legacy = {k: v for k, v in dataclasses.asdict(meanflow).items() if k != "time_embedding"}
    with pytest.raises(train.TrainingError, match=r"'time_embedding': \('pi05', 'smooth'\).*time_embedding=pi05 to resume"):
        train.check_same_model("run", legacy, meanflow)
    train.check_same_model("run", legacy, resolved("--config.method=flow"))  # pi05 both: fine
    train.check_same_model("run", {**legacy, "time_embedding": "smooth"}, meanflow)
    # any other resolved field that differs is refused too; compute-only ones may change
    with pytest.raises(train.TrainingError, match=r"'width': \(.*\)}$"):
        train.check_same_model("run", {**legacy, "time_embedding": "smooth", "width": meanflow.width + 8}, meanflow)
    train.check_same_model("run", {**legacy, "time_embedding": "smooth", "dtype": "bfloat16", "remat": False}, meanflow)
    bad, _ = configlib.parse_config_args(["--config", "tiny", "--config.model.time_embedding=steep"])
    with pytest.raises(train.TrainingError, match="time_embedding must be"):
        train.validate(bad)


def _demo_config(path):
    config, _ = configlib.parse_config_args(["--config", "tiny", f"--config.data.path={path}",
                                             "--config.data.generate=True", "--config.data.generate_suites=spatial"])
    return config


def test_starting_from_a_run_of_another_model_is_an_error(monkeypatch):
    """init.from refuses a parent whose architecture differs, before restoring any array."""
    config, _ = configlib.parse_config_args(["--config", "tiny", "--config.method=flow"])
    model_config = train.model_config_from(config)
    saved = dataclasses.asdict(model_config)
    parent = {"model_config": {**saved, "depth": model_config.depth + 1, "dtype": "bfloat16"}, "config": {"method": "flow"}}
    monkeypatch.setattr(ckpt_lib, "load_run_meta", lambda run_dir: parent)
    with pytest.raises(train.TrainingError, match=r"init.from=parent: model differs .*\{'depth': \(\d+, \d+\)\}$"):
        train.load_run_params(pathlib.Path("parent"), model_config, mesh=None)  # dtype may differ: not named


def test_runs_generating_the_same_dataset_at_once_never_share_files(tmp_path, monkeypatch):
    # Two trainings started side by side both find the default dataset missing. Each must
    # write its own copy; the first to finish publishes it and the other uses that one.
    import threading

    writers, barrier = [], threading.Barrier(2, timeout=30)

    def fake_generate(config, root, suites, image_size, backend):
        writers.append(root)
        (root / "meta").mkdir()
        barrier.wait()  # both generate at the same time
        (root / "data.bin").write_bytes(bytes([len(writers)]) * 64)
        (root / "meta" / "info.json").write_text("{}")

    monkeypatch.setattr(train, "_generate_demos", fake_generate)
    target = tmp_path / "demos"
    results = [None, None]
    threads = [threading.Thread(target=lambda i=i: results.__setitem__(i, train.prepare_data(_demo_config(target), 32)))
               for i in range(2)]
    for t in threads:
        t.start()
    for t in threads:
        t.join(60)
    assert results == [target, target] and len(set(writers)) == 2
    assert (target / "meta" / "info.json").is_file() and len((target / "data.bin").read_bytes()) == 64
    assert sorted(p.name for p in tmp_path.iterdir()) == ["demos"]  # no partial copy left behind


def test_a_dataset_of_another_demonstrator_is_used_with_a_warning(tmp_path, capsys):
    """A run asked to generate demos where a dataset already lies uses it, but says so when
    that dataset records another demonstrator version, or none (made before the record)."""
    from driftjax.data import LeRobotWriter
    from driftjax.data.synthetic import synthetic_episode, synthetic_features
    from driftjax.envs.expert import DEMONSTRATOR_VERSION

    feats = synthetic_features("libero", image_size=8)
    frames = synthetic_episode(np.random.default_rng(0), 4, feats)
    for name, source, warned in (("old", {"demonstrator": DEMONSTRATOR_VERSION - 1}, True), ("unrecorded", None, True),
                                 ("today", {"demonstrator": DEMONSTRATOR_VERSION}, False)):
        with LeRobotWriter(tmp_path / name, fps=10, features=feats, robot_type="panda", source=source) as w:
            w.add_episode(frames, "t")
        assert train.prepare_data(_demo_config(tmp_path / name), 32) == tmp_path / name  # used as it is
        out = capsys.readouterr().out
        assert ("warning: the dataset" in out) == warned, (name, out)
        if warned:
            assert str(tmp_path / name) in out and f"not today's {DEMONSTRATOR_VERSION}" in out
    config = _demo_config(tmp_path / "old")
    config.data.generate = False  # a dataset the run was only told to read: nothing to say
    train.prepare_data(config, 32)
    assert capsys.readouterr().out == ""


def test_each_suites_demos_are_generated_once_its_own_rollout_is_compiled(tmp_path, monkeypatch, capsys):
    """MJX demo generation: a suite is generated as soon as its rollout is compiled, while
    the later suites' still compile; the suites go in their given order, each with its own
    executable (a failed compile falls back to jit), and the all-compiled line that
    benchmarks/paper_table.py waits for comes only once every compile is done. Each suite's
    line names the persistent-cache entry its compile wrote (what gpu_session.sh carries)."""
    import concurrent.futures

    from driftjax import compile_cache
    from driftjax.envs import generate

    suites = ("spatial", "object", "goal")
    compiles = {name: concurrent.futures.Future() for name in suites}
    compiles["spatial"].set_result("spatial's rollout")
    generated, printed = [], []

    def fake_generate(name, episodes_per_task, out, *, compiled_rollout, **kwargs):
        generated.append((name, compiled_rollout, sorted(n for n, f in compiles.items() if f.done())))
        printed.append(capsys.readouterr().out)
        if not all(f.done() for f in compiles.values()):  # some compile still runs
            assert train.GENERATION_COMPILED not in printed[-1]
        later = {"spatial": "object", "object": "goal"}.get(name)
        if later:  # the next compile ends while this suite is generated; goal's fails, writing nothing
            if later != "goal":
                in_cache.add(f"jit__lambda-{later}-cache")
            compiles[later].set_result(None if later == "goal" else f"{later}'s rollout")

    in_cache = {"jit_older-cache"}  # there before the generation: nobody's

    def start_compiling(names, image_size, cache_keys):
        in_cache.add("jit__lambda-spatial-cache")  # spatial's compile, already done
        for name in names:  # each compile's key, as compile_cache.start_compiles hands it on
            cache_keys[name] = [compile_cache.CacheKey(f"{name}-digest", {"computation": f"{name}c0ffee" * 8,
                                                                            "backend version": "b" * 64})]
        return dict(compiles)

    monkeypatch.setattr(compile_cache, "cache_entries", lambda: frozenset(in_cache))
    monkeypatch.setattr(generate, "start_compiling_generation", start_compiling)
    monkeypatch.setattr(generate, "generate_suite", fake_generate)
    monkeypatch.setattr("driftjax.data.LeRobotWriter", lambda *a, **k: _NullWriter())
    train._generate_demos(_demo_config(tmp_path / "demos"), tmp_path / "demos", suites, 32, "mjx")
    assert generated == [("spatial", "spatial's rollout", ["spatial"]),
                         ("object", "object's rollout", ["object", "spatial"]),
                         ("goal", None, ["goal", "object", "spatial"])]
    out, deadline = "".join(printed), time.monotonic() + 10
    while train.GENERATION_COMPILED not in out and time.monotonic() < deadline:
        time.sleep(0.01)
        out += capsys.readouterr().out
    assert f"{train.GENERATION_COMPILED} of 3 suites side by side in" in out
    assert all(f"{name}'s generation rollout compiled at" in out for name in suites)
    for name in ("spatial", "object"):
        assert re.search(fr"{name}'s generation rollout compiled at \d+ s \(cache entry jit__lambda-{name}-cache\)",
                         out), out
    assert re.search(r"goal's generation rollout compiled at \d+ s \(nothing new in the persistent cache\)", out)
    for name in suites:  # each key and its parts, for carried_programs.py to set against another machine's
        computation = (f"{name}c0ffee" * 8)[:8]  # each part's first 8 hex digits
        assert f"{name}'s {train.KEY_LINE} {name}-digest: computation {computation}, backend version bbbbbbbb\n" in out


class _NullWriter:
    closed = False

    def close(self):
        self.closed = True


def test_an_interrupted_generation_leaves_no_dataset_behind(tmp_path, monkeypatch):
    def failing_generate(config, root, suites, image_size, backend):
        (root / "meta").mkdir()
        raise KeyboardInterrupt

    monkeypatch.setattr(train, "_generate_demos", failing_generate)
    with pytest.raises(KeyboardInterrupt):
        train.prepare_data(_demo_config(tmp_path / "demos"), 32)
    assert list(tmp_path.iterdir()) == []


def test_a_run_without_checkpoints_reads_its_demonstrator_from_its_dataset(tmp_path):
    """Before its first checkpoint (or for runs older than the checkpoints' record) a run's
    demonstrator is its dataset's; with the dataset gone too, it cannot be told: an error."""
    import json

    from driftjax.data import LeRobotWriter
    from driftjax.data.synthetic import synthetic_episode, synthetic_features

    feats = synthetic_features("libero", image_size=8)
    with LeRobotWriter(tmp_path / "demos", fps=10, features=feats, robot_type="panda",
                       source={"demonstrator": 7}) as w:
        w.add_episode(synthetic_episode(np.random.default_rng(0), 4, feats), "t")
    run = tmp_path / "run"
    run.mkdir()
    (run / "config.json").write_text(json.dumps({"data": {"path": str(tmp_path / "demos")}, "model": {"image_size": 8}}))
    assert train.run_demonstrator(run) == 7
    shutil.rmtree(tmp_path / "demos")
    with pytest.raises(train.TrainingError, match="which is gone"):
        train.run_demonstrator(run)
    assert train.run_demonstrator(tmp_path / "not-a-run") is None  # neither checkpoints nor config


def test_post_training_on_other_demonstrations_warns(dataset, tmp_path):
    from driftjax.data import LeRobotDataset, compute_norm_stats
    from driftjax.data.normalize import FeatureStats, NormStats

    stats = compute_norm_stats(LeRobotDataset(dataset))
    # A parent run's checkpoint metadata, as `checkpoint.load_run_meta` returns it.
    parent = {"norm_stats": stats.to_json(), "config": {"data": {"path": "data/parents-demos"}}}
    assert not train.is_driftjax_run("") and not train.is_driftjax_run(str(tmp_path))  # fresh init: no parent
    assert train.parent_data_warning(parent, dataset, stats) is None  # same demonstrations
    a = stats["actions"]
    shifted = NormStats({**stats.features, "actions": FeatureStats(a.mean, a.std, a.q01, a.q99 + 0.5)})
    warning = train.parent_data_warning(parent, "data/other", shifted)
    assert "gap: actions 0.5)" in warning  # state matches, so only actions is named
    assert "--config.data.path=data/parents-demos" in warning
    # A parent that generated its demos at the default path: the hint names that path.
    parent["config"] = {"seed": 42, "model": {"image_size": 32},
                        "data": {"path": "", "generate_suites": "spatial", "generate_episodes_per_task": 20}}
    warning = train.parent_data_warning(parent, "data/other", shifted)
    assert warning.endswith("--config.data.path=data/tabletop-spatial-32px-20demos-s42.")


def test_config_errors_name_the_valid_keys():
    with pytest.raises(configlib.ConfigError, match=r"train\.steps"):
        configlib.parse_config_args(["--config", "tiny", "--config.train.stpes=5"])
    with pytest.raises(configlib.ConfigError, match="expected an int"):
        configlib.parse_config_args(["--config", "tiny", "--config.train.steps=1e3"])
    with pytest.raises(configlib.ConfigError, match="not found"):
        configlib.parse_config_args(["--config", "no_such_config"])
    result = _run([sys.executable, "-m", "driftjax.train", "--config", "tiny", "--config.trian.steps=1"])
    assert result.returncode == 2 and "Valid keys" in result.stderr


# ---------------------------------------------------------------------------------------
# Resume after a kill.


def test_killed_run_resumes_to_the_same_params(dataset, tmp_path):
    steps = ["--config.train.steps=60", "--config.train.save_every=10", "--config.train.log_every=10"]
    straight = _run(_train_cmd(dataset, tmp_path / "straight", *steps))
    assert straight.returncode == 0, straight.stderr[-3000:]
    # Without a progress bar the run still reports: its data, the compile, every log interval.
    assert "4 episodes, 115 frames" in straight.stdout
    assert "first step (compile included)" in straight.stdout
    assert [line.split()[1] for line in straight.stdout.splitlines() if line.startswith("step ")] == \
        [f"{n}/60" for n in range(10, 61, 10)]

    killed_dir = tmp_path / "killed"
    proc = subprocess.Popen(_train_cmd(dataset, killed_dir, *steps), cwd=ROOT,
                            stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
    deadline = time.time() + 600
    while time.time() < deadline and proc.poll() is None:
        if (killed_dir / "checkpoints" / "20" / "commit_success.txt").exists():
            break
        time.sleep(0.02)
    proc.send_signal(signal.SIGKILL)
    proc.wait()
    assert proc.returncode == -signal.SIGKILL, "the run finished before it could be killed"
    last = ckpt_lib.Checkpointer(killed_dir).latest_step()
    assert last is not None and last < 60, last

    again = _run(_train_cmd(dataset, killed_dir, *steps))
    assert again.returncode == 1 and "--resume" in again.stderr  # never overwrite a run

    resumed = _run(_train_cmd(dataset, killed_dir, *steps, "--resume"))
    assert resumed.returncode == 0, resumed.stderr[-3000:]
    assert f"resumed {killed_dir} at step {last}" in resumed.stdout

    a, meta_a = _final_params(tmp_path / "straight")
    b, meta_b = _final_params(killed_dir)
    assert meta_a["step"] == meta_b["step"] == 60
    assert meta_a["data_position"] == meta_b["data_position"]
    for x, y in zip(jax.tree.leaves(a), jax.tree.leaves(b)):
        np.testing.assert_array_equal(np.asarray(x), np.asarray(y))

    # A checkpoint from a different config is refused with a clear error...
    other = _run(_train_cmd(dataset, killed_dir, *steps, "--config.method=flow", "--resume"))
    assert other.returncode == 1 and "different config" in other.stderr and "method" in other.stderr
    # ... and so is a damaged one.
    files = [p for p in (killed_dir / "checkpoints" / "60" / "params").rglob("*") if p.is_file()]
    victim = max(files, key=lambda p: p.stat().st_size)  # the array data
    victim.write_bytes(b"garbage" * 10)
    broken = _run(_train_cmd(dataset, killed_dir, "--config.train.steps=80", "--resume"))
    assert broken.returncode == 1 and "cannot be restored" in broken.stderr, broken.stderr[-2000:]


# ---------------------------------------------------------------------------------------
# NaN safety.


def test_nan_loss_stops_with_the_step_and_keeps_the_last_good_checkpoint(dataset, tmp_path, monkeypatch):
    real_model_batch = inputs.model_batch
    calls = {"n": 0}

    def poisoned(batch, *args, **kwargs):
        calls["n"] += 1
        out = real_model_batch(batch, *args, **kwargs)
        if calls["n"] >= 13:  # the 13th step sees NaN actions
            out["actions"] = np.full_like(out["actions"], np.nan)
        return out

    monkeypatch.setattr(inputs, "model_batch", poisoned)
    config, _ = configlib.parse_config_args(
        ["--config", "tiny", f"--config.data.path={dataset}", f"--config.run_dir={tmp_path / 'nan'}",
         "--config.train.progress=False", "--config.train.log_every=1", "--config.train.save_every=5"]
    )
    with pytest.raises(train.TrainingError, match=r"at step 13\b.*last good checkpoint is step 10"):
        train.train(config)
    params, meta = _final_params(tmp_path / "nan")
    assert meta["step"] == 10
    assert all(np.all(np.isfinite(np.asarray(x))) for x in jax.tree.leaves(params))


# ---------------------------------------------------------------------------------------
# Sharding.


def test_sharded_step_matches_single_device():
    # The script imports driftjax from this checkout whether or not it is installed.
    env = dict(os.environ, XLA_FLAGS="--xla_force_host_platform_device_count=4", JAX_PLATFORMS="cpu",
               PYTHONPATH=os.pathsep.join([str(ROOT), os.environ.get("PYTHONPATH", "")]))
    result = _run([sys.executable, str(ROOT / "tests" / "sharded_step_check.py")], env=env)
    assert result.returncode == 0, result.stdout[-3000:] + result.stderr[-3000:]
    assert "sharded step matches" in result.stdout


def test_libero_recipe_runs_a_few_steps_on_a_lerobot_dataset(dataset, tmp_path):
    """configs/libero.py end to end on a LIBERO-named LeRobot dataset (the tabletop generator's
    format), with the model shrunk to `tiny` so it runs on a CPU."""
    run_dir = tmp_path / "libero"
    result = _run([
        sys.executable, "-m", "driftjax.train", "--config", "libero", f"--config.data.path={dataset}",
        f"--config.run_dir={run_dir}", "--config.model.preset=tiny", "--config.model.dtype=float32",
        "--config.model.max_token_len=96", "--config.train.steps=3", "--config.train.batch_size=4",
        "--config.drift.num_siblings=2", "--config.train.fsdp=1", "--config.train.save_every=3",
        "--config.train.log_every=1", "--config.train.progress=False",
    ])
    assert result.returncode == 0, result.stderr[-3000:]
    meta = ckpt_lib.load_run_meta(run_dir)
    assert meta["step"] == 3 and meta["config"]["name"] == "libero" and meta["method"] == "drift"
    assert meta["cameras"] == ["image", "wrist_image"]

"""The policy server, end to end with the real `openpi-client` package as the client.

A 3-step CPU training run gives a real checkpoint; `python -m driftjax.serve` serves it on
127.0.0.1 (a free port the server picks and prints); openpi-client connects, reads the
metadata, sends LIBERO-key and tabletop-key observations and malformed ones.
"""

import pathlib
import queue
import re
import subprocess
import sys
import threading
import types

import numpy as np
import pytest

from driftjax import msgpack_numpy
from driftjax.data.synthetic import write_synthetic_dataset
from driftjax.runtime import LoadedPolicy
from driftjax.serve import BadRequest, PolicyServer, observation_from_request, short_name

ROOT = pathlib.Path(__file__).resolve().parents[1]
INSTALL = "python3 -m pip install --no-deps openpi-client==0.1.2"
SERVER_START_S = 150  # load + compile of the tiny policy on a loaded 2-core machine
SERVER_LIFETIME_S = 300  # watchdog: a hung server cannot hang the suite

# openpi-client 0.1.2 opens its connection without a context manager (websockets >= 14 warns).
pytestmark = pytest.mark.filterwarnings("ignore:connect\\(\\) must be used:DeprecationWarning")

try:
    from openpi_client import msgpack_numpy as openpi_msgpack
    from openpi_client import websocket_client_policy
except ImportError as err:  # a missing client is a broken test environment, never a skip
    openpi_msgpack = websocket_client_policy = None
    _IMPORT_ERROR = err


def _require_client():
    if websocket_client_policy is None:
        pytest.fail(
            f"openpi_client is not importable ({_IMPORT_ERROR}); install it with `{INSTALL}` "
            "(it pins numpy<2 in its metadata but works with numpy 2; --no-deps keeps jax's numpy)"
        )


# ---------------------------------------------------------------------------------------
# Wire format and request parsing (no server).


def test_msgpack_numpy_is_byte_compatible_with_openpi_client():
    _require_client()
    msg = {
        "observation/image": np.arange(2 * 3 * 3, dtype=np.uint8).reshape(2, 3, 3),
        "observation/state": np.linspace(-1, 1, 8),
        "mask": np.array([True, False]),
        "ids": np.arange(4, dtype=np.int32),
        "scalar": np.float32(2.5),
        "prompt": "pick up the red cube",
        "nested": {"x": np.zeros((0, 2), np.float16)},
    }
    assert msgpack_numpy.packb(msg) == openpi_msgpack.packb(msg)
    for encode, decode in ((openpi_msgpack.packb, msgpack_numpy.unpackb), (msgpack_numpy.packb, openpi_msgpack.unpackb)):
        out = decode(encode(msg))
        for key in ("observation/image", "observation/state", "mask", "ids"):
            assert out[key].dtype == msg[key].dtype and np.array_equal(out[key], msg[key]), key
        assert out["scalar"] == 2.5 and out["prompt"] == msg["prompt"]
        assert out["nested"]["x"].shape == (0, 2)


@pytest.mark.parametrize(
    "data, match",
    [
        (b"\xc1", "not a msgpack"),  # reserved byte
        (b"\x92\x01", "not a msgpack"),  # truncated array
        (msgpack_numpy.packb({"a": 1}) + b"\x00", "not a msgpack"),  # trailing bytes
        (msgpack_numpy.packb({b"__ndarray__": True, b"data": b"\x00" * 3, b"dtype": "<f4", b"shape": [1]}), "needs 4 bytes"),
        (msgpack_numpy.packb({b"__ndarray__": True, b"data": b"\x00" * 8, b"dtype": "|O", b"shape": [1]}), "not allowed"),
        (msgpack_numpy.packb({b"__ndarray__": True, b"data": b"", b"dtype": "<f4", b"shape": [-1]}), "non-negative"),
        (msgpack_numpy.packb({b"__ndarray__": True, b"data": b"", b"dtype": "nope", b"shape": [0]}), "unknown array dtype"),
    ],
)
def test_unpackb_rejects_malformed_bytes(data, match):
    with pytest.raises(msgpack_numpy.DecodeError, match=match):
        msgpack_numpy.unpackb(data)


def _img(seed, size=16):
    return np.random.default_rng(seed).integers(0, 256, (size, size, 3), dtype=np.uint8)


def test_request_keys_map_to_checkpoint_cameras_by_name():
    libero = ("image", "wrist_image")
    state = np.arange(8.0)
    for request in (
        {"observation/image": _img(0), "observation/wrist_image": _img(1), "observation/state": state, "prompt": "p"},
        {"wrist_image": _img(1), "image": _img(0), "state": state, "prompt": "p"},  # tabletop observe(); order free
        {"observation.images.image": _img(0), "observation.images.wrist_image": _img(1), "observation.state": state,
         "prompt": "p"},
        {"observation": {"image": _img(0), "wrist_image": _img(1), "state": state}, "prompt": "p"},  # nested
    ):
        images, s, prompt = observation_from_request(request, cameras=libero, state_dim=8)
        assert [np.array_equal(a, b) for a, b in zip(images, (_img(0), _img(1)))] == [True, True]
        assert s.dtype == np.float32 and np.array_equal(s, state) and prompt == "p"
    # LeRobot-named checkpoint cameras; (3, H, W) frames are transposed; default prompt.
    cams = ("observation.images.top", "observation.images.wrist")
    assert short_name(cams[0]) == "top"
    chw = np.transpose(_img(3), (2, 0, 1))
    images, _, prompt = observation_from_request(
        {"observation.images.wrist": _img(2), "observation/top": chw, "observation.state": state},
        cameras=cams, state_dim=8, default_prompt="do it",
    )
    assert np.array_equal(images[0], _img(3)) and np.array_equal(images[1], _img(2)) and prompt == "do it"


@pytest.mark.parametrize(
    "change, match",
    [
        ({"observation/wrist_image": None}, r"camera 'wrist_image': missing"),
        ({"image": _img(5)}, r"several keys match"),
        ({"observation/image": _img(0).astype(np.float32)}, r"dtype uint8"),
        ({"observation/image": np.zeros((16, 16), np.uint8)}, r"shape \(H, W, 3\)"),
        ({"observation/state": np.zeros(7)}, r"shape \(8,\)"),
        ({"observation/state": np.array(["a"] * 8)}, r"float or int"),
        ({"observation/state": np.array([0, 0, 0, np.inf, 0, 0, 0, 0])}, r"non-finite"),
        ({"observation/state": np.full(8, 1e300)}, r"non-finite"),  # overflows float32
        ({"prompt": 3}, r"'prompt' must be a string"),
        ({"prompt": None}, r"'prompt': missing"),
    ],
)
def test_malformed_requests_raise_bad_request(change, match):
    request = {"observation/image": _img(0), "observation/wrist_image": _img(1),
               "observation/state": np.zeros(8), "prompt": "p"}
    request.update(change)
    request = {k: v for k, v in request.items() if v is not None}
    with pytest.raises(BadRequest, match=match):
        observation_from_request(request, cameras=("image", "wrist_image"), state_dim=8)


class _FakePolicy:
    """The `LoadedPolicy` surface the server uses; `infer` misbehaves on request."""

    method, action_dim, state_dim, step = "flow", 7, 8, 5
    model_config = types.SimpleNamespace(action_horizon=4, image_size=16)

    def __init__(self):
        self.mode, self.calls = "ok", []

    def default_num_steps(self):
        return 10

    num_steps_or_default = LoadedPolicy.num_steps_or_default  # the real rule, on this fake's default
    ignored_steps_notice = LoadedPolicy.ignored_steps_notice

    def infer(self, images, state, prompt, key, *, num_steps=None):
        self.calls.append((len(images), prompt, num_steps))
        if self.mode == "raise":
            raise RuntimeError("device fell over")
        value = np.nan if self.mode == "nan" else 0.5
        return np.full((4, 7), value, np.float32)


def test_a_drifting_policy_is_served_at_one_step_whatever_was_asked(caplog):
    policy = _FakePolicy()
    policy.method = "drift"
    with caplog.at_level("WARNING", logger="driftjax.serve"):
        server = PolicyServer(policy, ["image"], num_steps=3)
    assert server.metadata()["num_steps"] == 1
    assert "--num-steps 3 ignored: drift heads generate in one pass" in caplog.text


def test_policy_server_replies_and_survives_internal_errors():
    policy = _FakePolicy()
    server = PolicyServer(policy, ["image", "wrist_image"], num_steps=3, seed=0, default_prompt="default")
    assert server.metadata()["num_steps"] == 3 and server.metadata()["cameras"] == ["image", "wrist_image"]
    assert PolicyServer(policy, ["image"]).metadata()["num_steps"] == 10  # none asked: the method's default
    conn = server.open_connection()
    frame = msgpack_numpy.packb({"image": _img(0), "wrist_image": _img(1), "state": np.zeros(8)})
    for mode, expected in (("raise", "device fell over"), ("nan", "non-finite actions")):
        policy.mode = mode
        reply = msgpack_numpy.unpackb(server.handle(frame, conn))
        assert reply["error_type"] == "internal" and expected in reply["error"], reply
    policy.mode = "ok"
    reply = msgpack_numpy.unpackb(server.handle(frame, conn))
    assert reply["actions"].shape == (4, 7) and np.all(reply["actions"] == 0.5)
    assert reply["server_timing"]["prev_total_ms"] >= 0
    assert policy.calls[-1] == (2, "default", 3)
    bad = msgpack_numpy.unpackb(server.handle(msgpack_numpy.packb({"image": _img(0)}), conn))
    assert bad["error_type"] == "bad_request" and "wrist_image" in bad["error"] and "state" in bad["error"]
    assert len(policy.calls) == 3 and conn.requests == 4  # the bad request never reached the model


# ---------------------------------------------------------------------------------------
# End to end: a trained checkpoint behind `python -m driftjax.serve`.


@pytest.fixture(scope="module")
def run_dir(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("serve")
    data = write_synthetic_dataset(tmp / "data", lengths=(12, 14), image_size=32)
    run = tmp / "run"
    cmd = [
        sys.executable, "-m", "driftjax.train", "--config", "tiny", f"--config.data.path={data}",
        f"--config.run_dir={run}", "--config.train.steps=3", "--config.train.save_every=3",
        "--config.train.progress=False",
    ]
    proc = subprocess.run(cmd, cwd=ROOT, capture_output=True, text=True, timeout=600)
    assert proc.returncode == 0, proc.stderr[-3000:]
    return run


@pytest.fixture(scope="module")
def server(run_dir, tmp_path_factory):
    """(port, process, log path) of a running server; stopped (by its pid) afterwards."""
    log = tmp_path_factory.mktemp("serve_log") / "server.log"
    cmd = [sys.executable, "-m", "driftjax.serve", "--checkpoint", str(run_dir), "--host", "127.0.0.1",
           "--port", "0", "--seed", "7", "--default-prompt", "pick up the red cube"]
    with open(log, "w") as err:
        proc = subprocess.Popen(cmd, cwd=ROOT, stdout=subprocess.PIPE, stderr=err, text=True)
    watchdog = threading.Timer(SERVER_LIFETIME_S, proc.kill)
    watchdog.start()
    lines: queue.Queue = queue.Queue()
    threading.Thread(target=lambda: [lines.put(line) for line in proc.stdout], daemon=True).start()
    try:
        try:
            line = lines.get(timeout=SERVER_START_S)
        except queue.Empty:
            pytest.fail(f"server did not start within {SERVER_START_S}s:\n{log.read_text()[-3000:]}")
        match = re.search(r"serving on ws://127\.0\.0\.1:(\d+)", line)
        assert match, f"unexpected first line {line!r}:\n{log.read_text()[-3000:]}"
        assert "warm-up inference" in log.read_text(), "the port opened before the warm-up ran"
        yield int(match.group(1)), proc, log
    finally:
        watchdog.cancel()
        proc.terminate()
        try:
            proc.wait(timeout=20)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait()


def _libero_obs(rng, size=224):
    """What openpi's LIBERO example client sends (images already resized to 224, uint8)."""
    return {
        "observation/image": rng.integers(0, 256, (size, size, 3), dtype=np.uint8),
        "observation/wrist_image": rng.integers(0, 256, (size, size, 3), dtype=np.uint8),
        "observation/state": rng.normal(size=8),
        "prompt": "put the bowl on the plate",
    }


def test_openpi_client_end_to_end(server, run_dir):
    _require_client()
    import jax  # noqa: PLC0415
    from websockets.sync.client import connect  # noqa: PLC0415

    from driftjax.runtime import load_policy  # noqa: PLC0415

    port, proc, log = server
    client = websocket_client_policy.WebsocketClientPolicy(host="127.0.0.1", port=port)
    meta = client.get_server_metadata()
    assert meta["method"] == "drift" and meta["cameras"] == ["image", "wrist_image"]
    assert (meta["action_horizon"], meta["action_dim"], meta["state_dim"]) == (10, 7, 8)
    assert meta["step"] == 3 and meta["num_steps"] == 1

    rng = np.random.default_rng(0)
    libero = _libero_obs(rng)
    reply = client.infer(libero)
    assert "error" not in reply, reply
    actions = reply["actions"]
    assert actions.shape == (10, 7) and actions.dtype == np.float32 and np.all(np.isfinite(actions))
    assert reply["server_timing"]["infer_ms"] > 0

    # The reply is exactly the runtime's unnormalized chunk for request 1's key
    # fold_in(key(seed=7), 1), with the cameras in the checkpoint's order.
    policy = load_policy(run_dir)
    key = jax.random.fold_in(jax.random.key(7), 1)
    images = [libero["observation/image"], libero["observation/wrist_image"]]
    expected = policy.infer(images, libero["observation/state"], libero["prompt"], key)
    np.testing.assert_allclose(actions, expected, rtol=1e-5, atol=1e-5)
    swapped = policy.infer(images[::-1], libero["observation/state"], libero["prompt"], key)
    assert not np.allclose(swapped, expected, atol=1e-4), "camera order should matter to this check"

    # The tabletop env's observe() keys (64 px frames, float32 state), default prompt.
    tabletop = {"image": _img(10, 64), "wrist_image": _img(11, 64), "state": rng.normal(size=8).astype(np.float32)}
    reply = client.infer(tabletop)
    assert "error" not in reply, reply
    assert reply["actions"].shape == (10, 7) and np.all(np.isfinite(reply["actions"]))
    assert reply["server_timing"]["prev_total_ms"] > 0

    # Malformed requests: an error map each, on the same connection.
    bad = {
        "missing wrist": {k: v for k, v in libero.items() if k != "observation/wrist_image"},
        "state shape": {**libero, "observation/state": np.zeros(5)},
        "image dtype": {**libero, "observation/image": libero["observation/image"].astype(np.float64) / 255},
        "nan state": {**libero, "observation/state": np.full(8, np.nan)},
        "not a map": [1, 2, 3],
    }
    for name, request in bad.items():
        reply = client.infer(request)
        assert set(reply) == {"error", "error_type"}, (name, reply)
        assert reply["error_type"] == "bad_request" and reply["error"].startswith("bad request: "), (name, reply)
    assert "wrist_image" in client.infer(bad["missing wrist"])["error"]

    # Undecodable bytes and a text frame from a second connection, while the first stays open.
    with connect(f"ws://127.0.0.1:{port}", compression=None, max_size=None, open_timeout=30) as raw:
        assert msgpack_numpy.unpackb(raw.recv(timeout=30))["cameras"] == ["image", "wrist_image"]
        for frame in (b"\xc1\x00garbage", "a text frame"):
            raw.send(frame)
            reply = msgpack_numpy.unpackb(raw.recv(timeout=30))
            assert reply["error_type"] == "bad_request", reply
        raw.send(openpi_msgpack.packb(tabletop))
        assert msgpack_numpy.unpackb(raw.recv(timeout=30))["actions"].shape == (10, 7)

    # Still serving the first connection, with a fresh key per request.
    again = client.infer(libero)
    assert "error" not in again and again["actions"].shape == (10, 7)
    assert not np.allclose(again["actions"], actions), "the same key was reused"
    assert proc.poll() is None, "server exited"
    text = log.read_text()
    assert "conn 1: open" in text and "conn 2: open" in text and "bad request" in text

"""A websocket policy server speaking openpi's protocol, for a driftjax checkpoint.

    python -m driftjax.serve --checkpoint RUN_DIR --port 8000

Robots and LIBERO set-ups that already drive openpi policies through `openpi-client`'s
`WebsocketClientPolicy` can drive a driftjax policy unchanged. The protocol, per
connection:

1. the server sends one binary frame: the metadata map (`PolicyServer.metadata`);
2. the client sends observations, each one binary frame holding a msgpack-numpy map
   (`driftjax.msgpack_numpy`, byte-compatible with openpi-client's);
3. the server answers each with one binary frame: ``{"actions": (H, A) float32,
   "server_timing": {"infer_ms": float, "prev_total_ms": float}}`` - or, for a request it
   cannot serve, ``{"error": str, "error_type": "bad_request" | "internal"}``, after which
   the connection stays open and the next request is served as usual.

Observation keys are matched to the checkpoint's cameras by name (`observation_from_request`
documents the rule), so openpi's LIBERO keys (``observation/image``, ...), the tabletop
environment's ``observe()`` keys (``image``, ``wrist_image``, ``state``) and LeRobot's
(``observation.images.<cam>``, ``observation.state``) all work. Inputs are normalized and
actions unnormalized with the checkpoint's own statistics (`driftjax.runtime`).

The policy is compiled and run once on a dummy observation before the port is opened, so
the first real request is as fast as the rest. Connections are served on threads; the
model runs one request at a time.
"""

from __future__ import annotations

import argparse
import dataclasses
import logging
import signal
import sys
import threading
import time
from typing import Any, Mapping, Sequence

import numpy as np

from driftjax import msgpack_numpy

logger = logging.getLogger("driftjax.serve")

# Request keys are reduced to a short name by dropping the first of these prefixes they
# start with; cameras of the checkpoint are reduced the same way (see `short_name`).
KEY_PREFIXES = ("observation/images/", "observation.images.", "observation/", "observation.", "images/", "images.")
STATE_NAME = "state"
PROMPT_KEY = "prompt"
MAX_IMAGE_SIDE = 4096  # pixels; larger frames are refused rather than resized
MAX_MESSAGE_BYTES = 64 * 2**20  # websocket frames above this close the connection (code 1009)
MAX_ERROR_CHARS = 2000  # error strings echo client data (shapes, values): keep them short


class BadRequest(ValueError):
    """A request the server cannot turn into an observation (the client's fault)."""


# ---------------------------------------------------------------------------------------
# Requests -> observations.


def short_name(key: str) -> str:
    """``observation/wrist_image`` / ``observation.images.wrist_image`` / ``wrist_image`` ->
    ``wrist_image``: the key without its first matching `KEY_PREFIXES` entry."""
    for prefix in KEY_PREFIXES:
        if key.startswith(prefix):
            return key[len(prefix) :]
    return key


def flatten_request(request: Mapping, prefix: str = "") -> dict[str, Any]:
    """Nested maps -> one level, keys joined by "/" (``{"observation": {"image": x}}`` ->
    ``{"observation/image": x}``), as openpi's nested observation dicts flatten."""
    out: dict[str, Any] = {}
    for key, value in request.items():
        if isinstance(key, bytes):
            key = key.decode("utf-8", "replace")
        name = f"{prefix}{key}"
        if isinstance(value, Mapping):
            out.update(flatten_request(value, f"{name}/"))
        else:
            out[name] = value
    return out


def _find(flat: Mapping[str, Any], name: str) -> tuple[str | None, list[str]]:
    """(the one key whose short name is `name`, or None; every key that matched)."""
    matches = [k for k in flat if short_name(k) == name]
    return (matches[0] if len(matches) == 1 else None), matches


def _spellings(name: str) -> str:
    return ", ".join(repr(p + name) for p in ("observation/", "", "observation.images."))


def _check_image(key: str, value: Any) -> np.ndarray:
    if not isinstance(value, np.ndarray):
        raise BadRequest(f"{key!r} must be a numpy uint8 array (H, W, 3), got {type(value).__name__}")
    if value.dtype != np.uint8:
        raise BadRequest(f"{key!r} must have dtype uint8 (0..255), got {value.dtype}")
    if value.ndim == 3 and value.shape[-1] != 3 and value.shape[0] == 3:
        value = np.transpose(value, (1, 2, 0))  # (3, H, W) as LeRobot / torch clients send it
    if value.ndim != 3 or value.shape[-1] != 3:
        raise BadRequest(f"{key!r} must have shape (H, W, 3) or (3, H, W), got {value.shape}")
    h, w = value.shape[:2]
    if not (1 <= h <= MAX_IMAGE_SIDE and 1 <= w <= MAX_IMAGE_SIDE):
        raise BadRequest(f"{key!r} is {h}x{w}; each side must be 1..{MAX_IMAGE_SIDE} pixels")
    return value


def _check_state(key: str, value: Any, state_dim: int) -> np.ndarray:
    if isinstance(value, (list, tuple)):  # clients without numpy send plain lists
        try:
            value = np.asarray(value)
        except ValueError as err:
            raise BadRequest(f"{key!r} is not a flat list of numbers") from err
    if not isinstance(value, np.ndarray):
        raise BadRequest(f"{key!r} must be a numpy array of shape ({state_dim},), got {type(value).__name__}")
    if value.dtype.kind not in "fiu":
        raise BadRequest(f"{key!r} must be a float or int array, got dtype {value.dtype}")
    if value.shape != (state_dim,):
        raise BadRequest(f"{key!r} must have shape ({state_dim},) for this checkpoint, got {value.shape}")
    with np.errstate(over="ignore"):  # float64 beyond float32's range becomes inf: refused below
        state = value.astype(np.float32)
    if not np.all(np.isfinite(state)):
        raise BadRequest(f"{key!r} has non-finite values (NaN/inf, or beyond float32): {value.tolist()}")
    return state


def _check_prompt(value: Any) -> str:
    if isinstance(value, np.ndarray) and value.dtype.kind in "US" and value.size == 1:
        value = value.reshape(()).item()
    if isinstance(value, bytes):
        try:
            value = value.decode("utf-8")
        except UnicodeDecodeError as err:
            raise BadRequest(f"{PROMPT_KEY!r} is not valid UTF-8") from err
    if not isinstance(value, str):
        raise BadRequest(f"{PROMPT_KEY!r} must be a string, got {type(value).__name__}")
    return value


def observation_from_request(
    request: Any, *, cameras: Sequence[str], state_dim: int, default_prompt: str | None = None
) -> tuple[list[np.ndarray], np.ndarray, str]:
    """A decoded request -> (images in the checkpoint's camera order, raw state, prompt).

    The matching rule: nested maps are flattened with "/"; every key is reduced to its
    short name by dropping one leading ``observation/images/``, ``observation.images.``,
    ``observation/``, ``observation.``, ``images/`` or ``images.``; each checkpoint camera
    (reduced the same way) takes the image whose short name equals its own, and the state
    is the value whose short name is ``state`` and the instruction the one whose short name
    is ``prompt`` (`default_prompt` when there is none). Each camera, the state and the
    prompt must match exactly one key; other keys are ignored.

    Args:
      request: the decoded message (must be a map).
      cameras: the checkpoint's camera names, in the model's order (run meta "cameras").
      state_dim: the raw state width the checkpoint was trained on.
      default_prompt: the instruction used when the request has no ``prompt``.
    Returns:
      images: list of (H, W, 3) uint8; state: (state_dim,) float32; prompt: str.
    Raises:
      BadRequest: naming every key that is missing, ambiguous or has the wrong type,
        dtype, shape or non-finite values.
    """
    if not isinstance(request, Mapping):
        raise BadRequest(f"request must be a map of observation keys, got {type(request).__name__}")
    flat = flatten_request(request)
    problems: list[str] = []
    images: list[np.ndarray] = []
    for cam in cameras:
        name = short_name(cam)
        key, matches = _find(flat, name)
        if key is None:
            problems.append(
                f"camera {cam!r}: "
                + (f"several keys match ({matches})" if matches else f"missing (send one of {_spellings(name)})")
            )
            continue
        try:
            images.append(_check_image(key, flat[key]))
        except BadRequest as err:
            problems.append(str(err))
    state = None
    key, matches = _find(flat, STATE_NAME)
    if key is None:
        problems.append(
            "state: " + (f"several keys match ({matches})" if matches else f"missing (send one of {_spellings(STATE_NAME)})")
        )
    else:
        try:
            state = _check_state(key, flat[key], state_dim)
        except BadRequest as err:
            problems.append(str(err))
    prompt = None
    key, matches = _find(flat, PROMPT_KEY)
    if key is not None:
        try:
            prompt = _check_prompt(flat[key])
        except BadRequest as err:
            problems.append(str(err))
    elif matches:
        problems.append(f"{PROMPT_KEY!r}: several keys match ({matches})")
    elif default_prompt is not None:
        prompt = default_prompt
    else:
        problems.append(f"{PROMPT_KEY!r}: missing (or start the server with --default-prompt)")
    if problems:
        raise BadRequest("; ".join(problems))
    return images, state, prompt


# ---------------------------------------------------------------------------------------
# The policy behind the socket.


@dataclasses.dataclass
class _Connection:
    """Per-connection bookkeeping (logging and openpi's ``prev_total_ms``)."""

    id: int
    requests: int = 0
    prev_total_ms: float | None = None


def _clip(text: str, limit: int = MAX_ERROR_CHARS) -> str:
    return text if len(text) <= limit else text[: limit - 15] + " ... (clipped)"


class PolicyServer:
    """Turns request bytes into reply bytes for one loaded policy; never raises.

    Args:
      policy: a `driftjax.runtime.LoadedPolicy`.
      cameras: the checkpoint's camera names, in model order.
      num_steps: integration steps of flow-style heads (None: the policy's default).
      seed: request n samples its noise from ``fold_in(key(seed), n)`` (n counts from 1 over
        the server's life, across connections), so a replayed session is reproducible.
      default_prompt: the instruction for requests without ``prompt``.
    """

    def __init__(self, policy, cameras: Sequence[str], *, num_steps: int | None = None, seed: int = 0,
                 default_prompt: str | None = None):
        import jax  # noqa: PLC0415 (keeps `import driftjax.serve` light for clients)

        if num_steps is not None and num_steps < 1:
            raise ValueError(f"num_steps must be >= 1, got {num_steps}")
        self.num_steps = policy.num_steps_or_default(num_steps)
        if notice := policy.ignored_steps_notice(num_steps):
            logger.warning("%s", notice)
        self.policy = policy
        self.cameras = tuple(cameras)
        self.default_prompt = default_prompt
        self._jax = jax
        self._base_key = jax.random.key(seed)
        self._lock = threading.Lock()  # one inference at a time; guards the request counter
        self._connections_lock = threading.Lock()  # connecting never waits for an inference
        self._num_requests = 0
        self._num_connections = 0

    def metadata(self) -> dict:
        """The map sent on connect (all plain msgpack types)."""
        p = self.policy
        return {
            "server": "driftjax",
            "method": p.method,
            "action_horizon": int(p.model_config.action_horizon),
            "action_dim": int(p.action_dim),
            "state_dim": int(p.state_dim),
            "cameras": list(self.cameras),
            "image_size": int(p.model_config.image_size),
            "step": int(p.step),
            "num_steps": int(self.num_steps),
            "default_prompt": self.default_prompt,
        }

    def infer(self, images, state, prompt, key) -> np.ndarray:
        """(H, action_dim) float32 actions in the dataset's units (preprocess, model, unnormalize)."""
        return self.policy.infer(images, state, prompt, key, num_steps=self.num_steps)

    def warmup(self) -> float:
        """Compiles and runs the policy once on a black, zero-state observation; seconds."""
        size = int(self.policy.model_config.image_size)
        images = [np.zeros((size, size, 3), np.uint8) for _ in self.cameras]
        state = np.zeros((self.policy.state_dim,), np.float32)
        t0 = time.perf_counter()
        actions = self.infer(images, state, self.default_prompt or "warm up", self._jax.random.key(0))
        if actions.shape != (self.policy.model_config.action_horizon, self.policy.action_dim):
            raise RuntimeError(f"warm-up produced actions of shape {actions.shape}")
        return time.perf_counter() - t0

    def open_connection(self) -> _Connection:
        with self._connections_lock:
            self._num_connections += 1
            return _Connection(self._num_connections)

    def handle(self, message: bytes | str, conn: _Connection) -> bytes:
        """One request frame -> one reply frame (actions or an error map)."""
        t0 = time.perf_counter()
        conn.requests += 1
        tag = f"conn {conn.id} req {conn.requests}"
        try:
            if isinstance(message, str):
                raise BadRequest("expected a binary frame (msgpack), got a text frame")
            try:
                request = msgpack_numpy.unpackb(message)
            except msgpack_numpy.DecodeError as err:
                raise BadRequest(str(err)) from err
            images, state, prompt = observation_from_request(
                request, cameras=self.cameras, state_dim=self.policy.state_dim, default_prompt=self.default_prompt
            )
            with self._lock:
                self._num_requests += 1
                key = self._jax.random.fold_in(self._base_key, self._num_requests)
                t_infer = time.perf_counter()
                actions = self.infer(images, state, prompt, key)
                infer_ms = 1e3 * (time.perf_counter() - t_infer)
            if not np.all(np.isfinite(actions)):
                raise RuntimeError("the policy produced non-finite actions")
            timing = {"infer_ms": infer_ms}
            if conn.prev_total_ms is not None:
                timing["prev_total_ms"] = conn.prev_total_ms
            reply = msgpack_numpy.packb({"actions": np.asarray(actions, np.float32), "server_timing": timing})
            logger.info("%s: ok, %d bytes in, infer %.1f ms, prompt %r", tag, len(message), infer_ms, prompt[:60])
        except BadRequest as err:
            text = _clip(f"bad request: {err}")
            logger.warning("%s: %s", tag, text)
            reply = msgpack_numpy.packb({"error": text, "error_type": "bad_request"})
        except Exception as err:  # the server outlives any one request
            logger.exception("%s: internal error", tag)
            text = _clip(f"internal error: {type(err).__name__}: {err}")
            reply = msgpack_numpy.packb({"error": text, "error_type": "internal"})
        conn.prev_total_ms = 1e3 * (time.perf_counter() - t0)
        return reply


# ---------------------------------------------------------------------------------------
# The websocket loop.


def make_websocket_server(policy_server: PolicyServer, host: str, port: int):
    """A bound `websockets.sync.server.Server` (not yet serving; port 0 picks a free one)."""
    from websockets.exceptions import ConnectionClosed  # noqa: PLC0415
    from websockets.sync.server import serve  # noqa: PLC0415

    metadata = msgpack_numpy.packb(policy_server.metadata())

    def handler(websocket) -> None:
        conn = policy_server.open_connection()
        peer = websocket.remote_address
        logger.info("conn %d: open from %s", conn.id, peer)
        try:
            websocket.send(metadata)
            for message in websocket:
                websocket.send(policy_server.handle(message, conn))
        except ConnectionClosed:
            pass
        finally:
            logger.info("conn %d: closed after %d requests", conn.id, conn.requests)

    # compression off and a generous frame size: images are incompressible (openpi's choice).
    return serve(handler, host, port, compression=None, max_size=MAX_MESSAGE_BYTES)


def check_port_free(host: str, port: int) -> None:
    """Fails fast (before minutes of loading and compiling) when the port cannot be bound.

    The port itself is bound only after the warm-up: a socket listening during the warm-up
    would let clients connect and then hang instead of being refused.
    """
    import socket  # noqa: PLC0415

    if port == 0:
        return
    family = socket.AF_INET6 if ":" in host else socket.AF_INET
    with socket.socket(family, socket.SOCK_STREAM) as sock:
        sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)  # as the real server does
        try:
            sock.bind((host, port))
        except OSError as err:
            raise SystemExit(f"error: cannot listen on {host}:{port}: {err}") from err


def run_server(policy_server: PolicyServer, host: str, port: int) -> None:
    """Serves until SIGINT/SIGTERM; prints ``serving on ws://HOST:PORT`` once listening."""
    try:
        server = make_websocket_server(policy_server, host, port)
    except OSError as err:  # port taken, bad interface, no permission
        raise SystemExit(f"error: cannot listen on {host}:{port}: {err}") from err
    bound_host, bound_port = server.socket.getsockname()[:2]

    # shutdown() blocks until every connection is closed, so it cannot run inside the signal
    # handler (that would stall serve_forever's thread); it runs on its own thread and the
    # main thread waits for it once serve_forever has returned.
    stopper = threading.Thread(target=server.shutdown, name="shutdown")

    def start_shutdown() -> None:
        try:
            stopper.start()
        except RuntimeError:  # already started (a second signal)
            pass

    def stop(signum, _frame):
        logger.info("signal %d: shutting down", signum)
        start_shutdown()

    if threading.current_thread() is threading.main_thread():
        signal.signal(signal.SIGTERM, stop)
        signal.signal(signal.SIGINT, stop)
    print(f"serving on ws://{bound_host}:{bound_port}", flush=True)
    logger.info("metadata: %s", policy_server.metadata())
    try:
        server.serve_forever()
    finally:
        start_shutdown()
        stopper.join()
    logger.info("stopped")


def _parse_args(argv):
    p = argparse.ArgumentParser(prog="python -m driftjax.serve", description=__doc__.split("\n\n")[0])
    p.add_argument("--checkpoint", required=True, help="a driftjax run directory")
    p.add_argument("--port", type=int, default=8000, help="TCP port (0: any free port; printed on start)")
    p.add_argument("--host", default="0.0.0.0", help="interface to listen on")
    p.add_argument("--num-steps", type=int, default=None,
                   help="integration steps of flow/meanflow/snapflow heads (default: 1 for one-step heads, "
                        "else the config's eval.num_steps); ignored by drift heads")
    p.add_argument("--seed", type=int, default=0, help="seed of the action noise")
    p.add_argument("--no-ema", action="store_true", help="serve the raw params instead of the EMA ones")
    p.add_argument("--default-prompt", default=None, help="instruction for requests without 'prompt'")
    p.add_argument("--step", type=int, default=None, help="checkpoint step (default: the latest)")
    p.add_argument("--dtype", choices=("float32", "bfloat16"), default=None, help="override the compute dtype")
    return p.parse_args(argv)


def main(argv: Sequence[str] | None = None) -> int:
    args = _parse_args(argv)
    if args.num_steps is not None and args.num_steps < 1:
        raise SystemExit(f"error: --num-steps must be >= 1, got {args.num_steps}")
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(levelname)s %(name)s: %(message)s")
    for chatty in ("absl", "jax", "websockets"):  # orbax logs every restore step; we log connections
        logging.getLogger(chatty).setLevel(logging.WARNING)
    check_port_free(args.host, args.port)
    from driftjax import checkpoint as ckpt_lib  # noqa: PLC0415 (jax loads here, after arg errors)
    from driftjax import runtime  # noqa: PLC0415
    from driftjax.compile_cache import enable_compilation_cache  # noqa: PLC0415

    enable_compilation_cache()
    try:
        meta = ckpt_lib.load_run_meta(args.checkpoint, args.step)
        policy = runtime.load_policy(args.checkpoint, step=args.step, use_ema=not args.no_ema, dtype=args.dtype)
    except ckpt_lib.CheckpointError as err:
        print(f"error: {err}", file=sys.stderr)
        return 2
    cameras = meta.get("cameras")
    if not cameras:
        print(f"error: checkpoint {args.checkpoint} records no camera names (run meta 'cameras')", file=sys.stderr)
        return 2
    server = PolicyServer(policy, cameras, num_steps=args.num_steps, seed=args.seed, default_prompt=args.default_prompt)
    logger.info("loaded %s policy, step %d, cameras %s, state %d -> actions (%d, %d)", policy.method, policy.step,
                list(cameras), policy.state_dim, policy.model_config.action_horizon, policy.action_dim)
    seconds = server.warmup()
    logger.info("warm-up inference (compile + run): %.1f s", seconds)
    run_server(server, args.host, args.port)
    return 0


if __name__ == "__main__":
    sys.exit(main())

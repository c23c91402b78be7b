"""Batches of (images, state, action chunk, prompt) from a LeRobot dataset, resumable.

Sampling. Every frame of every episode starts one sample (its action chunk runs H steps
forward, masked past the episode's end). Epoch `e` visits the frames in the order
`permutation(seed, e)`; batch `i` of the epoch is rows `[i*B, (i+1)*B)` of it. A batch is
therefore a pure function of (seed, epoch, i): the loader's position `{"epoch", "index"}`
is all a checkpoint needs, and a resumed loader yields exactly the batches the
uninterrupted one would have.

Processes. `batch_size` is the GLOBAL batch. With `process_count` P, process p takes the
p-th of P equal slices of each global batch and decodes only those images, so the union
over processes is the single-process batch.

Prefetch. A background thread builds up to `prefetch` batches ahead (images decoded by
`num_workers` threads; Pillow releases the GIL while decoding) while the accelerator runs
the step. The position advances only when a batch is handed to the caller, so prefetched
but unconsumed batches are neither lost nor duplicated by a checkpoint.

Memory. Numeric columns are held in RAM, normalized once. Images stay PNG-encoded in RAM
(see `LeRobotDataset`) and are decoded + resized on first use; with `cache_images` the
resized uint8 frames are kept, so from the second epoch on a batch costs no decoding. The
cache (N x cameras x S x S x 3 bytes, e.g. 5k frames x 2 x 224² ≈ 1.5 GB) is allocated
lazily by the OS and filled as frames are touched; "auto" enables it under
`cache_budget_bytes`.
"""

from __future__ import annotations

import concurrent.futures
import math
import queue
import threading
from collections.abc import Iterator, Mapping
from typing import Any

import numpy as np

from driftjax.data import transforms
from driftjax.data.features import FeatureMap, detect_feature_map
from driftjax.data.normalize import NormStats, compute_norm_stats, normalize

_DONE = object()


class DataLoader:
    """Iterates over training batches of a `LeRobotDataset`.

    Args:
      dataset: a `LeRobotDataset`.
      batch_size: global batch size B (over all processes).
      horizon: action chunk length H.
      seed: shuffling seed; with the epoch number it fixes every batch.
      image_size: side S of the square images handed to the model (uint8, resized with
        aspect-preserving padding).
      norm_stats: `NormStats` with "state" and "actions"; None computes them from the
        dataset (available as `loader.norm_stats`, to save with the checkpoint).
      feature_map: override for `detect_feature_map` (name, FeatureMap or dict).
      shuffle: permute frames each epoch (else dataset order).
      drop_last: drop an epoch's final partial batch (keeps shapes fixed for jit); without
        it the last batch is smaller.
      prefetch: batches built ahead in a background thread; 0 builds them on demand.
      num_workers: threads decoding images within a batch.
      process_index, process_count: this process's slice of each global batch.
      model_dim: width state and actions are zero-padded to (32 for pi0.5).
      num_cameras: image slots per sample; extra slots are black with image_mask False
        (pi0.5 has 3: base, left wrist, right wrist). None: the dataset's camera count.
      cache_images: True / False / "auto" (cache if it fits `cache_budget_bytes`).
      num_epochs: stop after this many epochs; None iterates forever.

    Yields dicts of numpy arrays (b = B / process_count):
      images (b, N_cam, S, S, 3) uint8, image_mask (b, N_cam) bool,
      state (b, model_dim) float32 normalized, state_mask (b, model_dim) bool,
      actions (b, H, model_dim) float32 normalized, dim_mask (b, model_dim) bool,
      step_mask (b, H) bool (False past the episode's end), prompt: list of b str,
      episode_index (b,) int64, frame_index (b,) int64.
    """

    def __init__(
        self,
        dataset,
        *,
        batch_size: int,
        horizon: int,
        seed: int,
        image_size: int = 224,
        norm_stats: NormStats | None = None,
        feature_map: str | FeatureMap | Mapping[str, Any] | None = None,
        shuffle: bool = True,
        drop_last: bool = True,
        prefetch: int = 2,
        num_workers: int = 1,
        process_index: int = 0,
        process_count: int = 1,
        model_dim: int = transforms.MODEL_DIM,
        num_cameras: int | None = None,
        cache_images: bool | str = "auto",
        cache_budget_bytes: int = 2 << 30,
        num_epochs: int | None = None,
    ):
        if batch_size < 1 or horizon < 1:
            raise ValueError(f"batch_size and horizon must be >= 1, got {batch_size}, {horizon}")
        if not 0 <= process_index < process_count:
            raise ValueError(f"process_index {process_index} not in [0, {process_count})")
        if batch_size % process_count:
            raise ValueError(f"global batch {batch_size} does not split over {process_count} processes")
        self.dataset = dataset
        self.batch_size, self.horizon, self.seed = int(batch_size), int(horizon), int(seed)
        self.image_size = int(image_size)
        self.shuffle, self.drop_last = bool(shuffle), bool(drop_last)
        self.prefetch, self.num_workers = int(prefetch), max(1, int(num_workers))
        self.process_index, self.process_count = int(process_index), int(process_count)
        self.model_dim, self.num_epochs = int(model_dim), num_epochs
        self.feature_map = detect_feature_map(dataset.features, feature_map, where=str(dataset.root))
        self.norm_stats = norm_stats if norm_stats is not None else compute_norm_stats(dataset, self.feature_map)
        n = dataset.num_frames
        self.num_frames = n
        if drop_last and n < batch_size:
            raise ValueError(f"{dataset.root}: {n} frames are fewer than one batch of {batch_size}")

        cams = self.feature_map.cameras
        self.num_cameras = len(cams) if num_cameras is None else int(num_cameras)
        if self.num_cameras < len(cams):
            raise ValueError(f"num_cameras={num_cameras} but the feature map has cameras {list(cams)}")

        # Normalize and pad the numeric columns once; batches then only gather rows.
        state = dataset.numeric(self.feature_map.state).reshape(n, -1)
        actions = dataset.numeric(self.feature_map.actions).reshape(n, -1)
        for name, x in (("state", state), ("actions", actions)):
            if self.norm_stats[name].dim != x.shape[1]:
                raise ValueError(
                    f"{dataset.root}: {name} has {x.shape[1]} dims but the norm stats have "
                    f"{self.norm_stats[name].dim} (stats from another dataset?)"
                )
        self._state, self._state_mask = transforms.pad_to_dim(normalize(state, self.norm_stats["state"]), model_dim)
        self._actions, self._dim_mask = transforms.pad_to_dim(
            normalize(actions, self.norm_stats["actions"]), model_dim
        )
        self._image_mask = np.arange(self.num_cameras) < len(cams)

        s = self.image_size
        cache_bytes = n * len(cams) * s * s * 3
        if cache_images == "auto":
            cache_images = cache_bytes <= cache_budget_bytes
        self._cache = np.zeros((n, len(cams), s, s, 3), np.uint8) if cache_images and cams else None
        self._cached = np.zeros((n, len(cams)), bool)

        self._epoch, self._index = 0, 0
        self._order: tuple[int, np.ndarray] | None = None  # (epoch, permutation), swapped atomically
        self._active_stop: threading.Event | None = None
        self._pool = (
            concurrent.futures.ThreadPoolExecutor(self.num_workers, thread_name_prefix="driftjax-decode")
            if self.num_workers > 1
            else None
        )

    # -- positions ---------------------------------------------------------------------
    def __len__(self) -> int:
        """Batches per epoch."""
        if self.drop_last:
            return self.num_frames // self.batch_size
        return math.ceil(self.num_frames / self.batch_size)

    @property
    def local_batch_size(self) -> int:
        return self.batch_size // self.process_count

    def state_dict(self) -> dict[str, Any]:
        """Position of the next batch to be yielded (JSON-serializable)."""
        return {
            "epoch": self._epoch,
            "index": self._index,
            "seed": self.seed,
            "batch_size": self.batch_size,
            "num_frames": self.num_frames,
            "shuffle": self.shuffle,
        }

    def load_state_dict(self, state: Mapping[str, Any]) -> None:
        """Moves to a saved position; the next `iter(loader)` starts there.

        Raises ValueError if the state was saved with a different seed, batch size, dataset
        size or shuffle setting (the batches would not be the same ones).
        """
        for key in ("seed", "batch_size", "num_frames", "shuffle"):
            if key in state and state[key] != getattr(self, key):
                raise ValueError(
                    f"loader state was saved with {key}={state[key]!r}, this loader has {getattr(self, key)!r}"
                )
        epoch, index = int(state["epoch"]), int(state["index"])
        if not 0 <= index <= len(self):
            raise ValueError(f"loader state index {index} is outside an epoch of {len(self)} batches")
        if index == len(self):
            epoch, index = epoch + 1, 0
        self._stop_active()
        self._epoch, self._index = epoch, index

    def _next_position(self, epoch: int, index: int) -> tuple[int, int]:
        return (epoch, index + 1) if index + 1 < len(self) else (epoch + 1, 0)

    def _positions(self, epoch: int, index: int) -> Iterator[tuple[int, int]]:
        while self.num_epochs is None or epoch < self.num_epochs:
            yield epoch, index
            epoch, index = self._next_position(epoch, index)

    def epoch_order(self, epoch: int) -> np.ndarray:
        """(N,) dataset rows in the order epoch `epoch` visits them."""
        cached = self._order
        if cached is not None and cached[0] == epoch:
            return cached[1]
        if self.shuffle:
            rng = np.random.default_rng(np.random.SeedSequence([self.seed, epoch]))
            order = rng.permutation(self.num_frames)
        else:
            order = np.arange(self.num_frames)
        self._order = (epoch, order)
        return order

    def batch_rows(self, epoch: int, index: int) -> np.ndarray:
        """Dataset rows of this process's slice of global batch `index` of `epoch`."""
        rows = self.epoch_order(epoch)[index * self.batch_size : (index + 1) * self.batch_size]
        if len(rows) == self.batch_size:
            b = self.local_batch_size
            return rows[self.process_index * b : (self.process_index + 1) * b]
        return np.array_split(rows, self.process_count)[self.process_index]  # final partial batch

    # -- building batches --------------------------------------------------------------
    def _image(self, row: int, cam: int) -> np.ndarray:
        if self._cache is not None and self._cached[row, cam]:
            return self._cache[row, cam]
        key = self.feature_map.cameras[cam]
        img = self.dataset.image(key, row, size=self.image_size)
        if self._cache is not None:
            # Two threads may decode the same frame at once; both write identical bytes.
            self._cache[row, cam] = img
            self._cached[row, cam] = True
        return img

    def _images_of(self, row: int) -> np.ndarray:
        out = np.zeros((self.num_cameras, self.image_size, self.image_size, 3), np.uint8)
        for cam in range(len(self.feature_map.cameras)):
            out[cam] = self._image(row, cam)
        return out

    def make_batch(self, rows: np.ndarray) -> dict[str, Any]:
        """The batch dict for dataset `rows` (b,)."""
        rows = np.asarray(rows, np.int64)
        b = len(rows)
        ds = self.dataset
        chunk_rows, step_mask = transforms.chunk_indices(rows, ds.episode_end[rows], self.horizon)
        if self._pool is not None and b > 1:
            images = list(self._pool.map(self._images_of, rows.tolist()))
        else:
            images = [self._images_of(r) for r in rows.tolist()]
        return {
            "images": np.stack(images) if images else np.zeros((0, self.num_cameras, self.image_size, self.image_size, 3), np.uint8),
            "image_mask": np.broadcast_to(self._image_mask, (b, self.num_cameras)).copy(),
            "state": self._state[rows],
            "state_mask": np.broadcast_to(self._state_mask, (b, self.model_dim)).copy(),
            "actions": self._actions[chunk_rows],
            "dim_mask": np.broadcast_to(self._dim_mask, (b, self.model_dim)).copy(),
            "step_mask": step_mask,
            "prompt": [ds.prompt(r) for r in rows.tolist()],
            "episode_index": ds.episode_index[rows].astype(np.int64),
            "frame_index": ds.frame_index[rows].astype(np.int64),
        }

    # -- iteration ---------------------------------------------------------------------
    def _stop_active(self):
        if self._active_stop is not None:
            self._active_stop.set()
            self._active_stop = None

    def __iter__(self) -> Iterator[dict[str, Any]]:
        """Batches from the current position on (a new `iter` stops an older one)."""
        self._stop_active()
        stop = threading.Event()
        self._active_stop = stop
        positions = self._positions(self._epoch, self._index)
        if self.prefetch <= 0:
            return self._iter_sync(positions, stop)
        return self._iter_prefetch(positions, stop)

    def _deliver(self, pos: tuple[int, int]):
        self._epoch, self._index = self._next_position(*pos)

    def _iter_sync(self, positions, stop: threading.Event):
        for pos in positions:
            if stop.is_set():
                return
            batch = self.make_batch(self.batch_rows(*pos))
            self._deliver(pos)
            yield batch

    def _iter_prefetch(self, positions, stop: threading.Event):
        q: queue.Queue = queue.Queue(maxsize=self.prefetch)

        def put(item) -> bool:
            while not stop.is_set():
                try:
                    q.put(item, timeout=0.1)
                    return True
                except queue.Full:
                    continue
            return False

        def produce():
            try:
                for pos in positions:
                    if stop.is_set() or not put((pos, self.make_batch(self.batch_rows(*pos)))):
                        return
                put(_DONE)
            except BaseException as e:  # noqa: BLE001 (re-raised in the consumer)
                put(e)

        thread = threading.Thread(target=produce, name="driftjax-prefetch", daemon=True)
        thread.start()
        try:
            while True:
                try:
                    item = q.get(timeout=0.1)
                except queue.Empty:
                    if stop.is_set() or not thread.is_alive():
                        return  # superseded, or the producer ended without a word
                    continue
                if item is _DONE:
                    return
                if isinstance(item, BaseException):
                    raise item
                pos, batch = item
                if stop.is_set():  # superseded by a newer iterator or load_state_dict
                    return
                self._deliver(pos)
                yield batch
        finally:
            stop.set()
            thread.join(timeout=5.0)

    def close(self):
        """Stops the prefetch thread and the decode pool."""
        self._stop_active()
        if self._pool is not None:
            self._pool.shutdown(wait=False)
            self._pool = None

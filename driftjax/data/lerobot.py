"""LeRobot-format datasets on disk: a writer and a validating reader (v2.1 and v3.0).

Layouts (paths relative to the dataset root):

  v2.1  meta/info.json, meta/episodes.jsonl, meta/tasks.jsonl, meta/stats.json,
        meta/episodes_stats.jsonl, data/chunk-{c:03d}/episode_{e:06d}.parquet (one episode
        per file), videos/chunk-{c:03d}/{key}/episode_{e:06d}.mp4 for video features.
  v3.0  meta/info.json, meta/tasks.parquet, meta/stats.json,
        meta/episodes/chunk-{c:03d}/file-{f:03d}.parquet (one row per episode: length,
        tasks, the rows it spans in the data files), data/chunk-{c:03d}/file-{f:03d}.parquet
        (many episodes per file), videos/{key}/chunk-{c:03d}/file-{f:03d}.mp4.

Every data file has the standard columns `timestamp` (float32 s), `frame_index`,
`episode_index`, `index` (global frame number) and `task_index` (int64) beside the
features. Image features are stored as a struct `{"bytes": PNG, "path": str}` per row, the
way Hugging Face `datasets` stores `Image()` features (and openpi's LIBERO conversion).

The reader keeps numeric columns in RAM as numpy arrays and image columns as the still
encoded PNG bytes (one Arrow binary buffer per camera): a few thousand frames cost a few
tens of MB, and decoding happens per sample in the loader (which can cache the resized
uint8 frames, see `driftjax.data.loader`).
"""

from __future__ import annotations

import concurrent.futures
import dataclasses
import io
import json
import math
import os
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np
import pyarrow as pa
import pyarrow.compute as pc
import pyarrow.parquet as pq
from PIL import Image

from driftjax.data import video as video_lib

CHUNKS_SIZE = 1000
V21 = "v2.1"
V30 = "v3.0"
V21_DATA_PATH = "data/chunk-{episode_chunk:03d}/episode_{episode_index:06d}.parquet"
V21_VIDEO_PATH = "videos/chunk-{episode_chunk:03d}/{video_key}/episode_{episode_index:06d}.mp4"
V30_DATA_PATH = "data/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet"
V30_VIDEO_PATH = "videos/{video_key}/chunk-{chunk_index:03d}/file-{file_index:03d}.mp4"
V30_EPISODES_PATH = "meta/episodes/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet"

SOURCE_KEY = "driftjax_source"  # info.json: what produced the dataset (`LeRobotWriter`'s ``source``)


def source_of(info: Mapping[str, Any]) -> dict | None:
    """The ``source`` record a `LeRobotWriter` wrote into a dataset's info.json, or None
    (a dataset from elsewhere, or one written before the record existed)."""
    return info.get(SOURCE_KEY)


# Columns LeRobot adds to every frame, with their feature entries in info.json.
STANDARD_FEATURES: dict[str, dict[str, Any]] = {
    "timestamp": {"dtype": "float32", "shape": [1], "names": None},
    "frame_index": {"dtype": "int64", "shape": [1], "names": None},
    "episode_index": {"dtype": "int64", "shape": [1], "names": None},
    "index": {"dtype": "int64", "shape": [1], "names": None},
    "task_index": {"dtype": "int64", "shape": [1], "names": None},
}
IMAGE_DTYPES = ("image", "video")


class DatasetError(ValueError):
    """A dataset on disk is malformed; the message names the file and the problem."""


def _is_image(spec: Mapping[str, Any]) -> bool:
    return spec.get("dtype") in IMAGE_DTYPES


def _image_hw(spec: Mapping[str, Any]) -> list[int]:
    """[H, W] of an image feature, whose shape is (H, W, C) or, by its names, (C, H, W).
    Frames are always decoded to RGB, so the channel count is not compared."""
    shape, names = list(spec["shape"]), spec.get("names") or []
    if len(shape) == 3 and names and str(names[0]).startswith("channel"):
        return shape[1:3]
    return shape[:2]


def _encode_png(img: np.ndarray) -> bytes:
    buf = io.BytesIO()
    # Level 1: several times faster than the default and only ~10% larger on renders.
    Image.fromarray(img).save(buf, format="PNG", compress_level=1)
    return buf.getvalue()


def decode_image(data: bytes) -> np.ndarray:
    """PNG/JPEG bytes -> (H, W, 3) uint8 RGB."""
    with Image.open(io.BytesIO(data)) as im:
        if im.mode != "RGB":
            im = im.convert("RGB")
        return np.asarray(im, dtype=np.uint8)


def _hf_feature(spec: Mapping[str, Any]) -> dict[str, Any]:
    """The Hugging Face `datasets` feature description of one column (parquet metadata)."""
    if spec["dtype"] == "image":
        return {"_type": "Image"}
    shape = list(spec["shape"])
    value = {"dtype": spec["dtype"], "_type": "Value"}
    if shape == [1]:
        return value
    for n in reversed(shape):
        value = {"feature": value, "length": n, "_type": "Sequence"}
    return value


def _arrow_type(spec: Mapping[str, Any]) -> pa.DataType:
    """Arrow type of a feature column: the image struct, a scalar, or fixed-size lists
    nested like the shape (what `datasets` writes for `Sequence(length=n)`)."""
    if spec["dtype"] == "image":
        return pa.struct([("bytes", pa.binary()), ("path", pa.string())])
    t = pa.from_numpy_dtype(np.dtype(spec["dtype"]))
    shape = list(spec["shape"])
    if shape == [1]:
        return t
    for n in reversed(shape):
        t = pa.list_(t, n)
    return t


def _arrow_column(values: np.ndarray, spec: Mapping[str, Any]) -> pa.Array:
    """(T, *shape) numpy -> one Arrow column of `_arrow_type(spec)`."""
    shape = list(spec["shape"])
    arr: pa.Array = pa.array(values.reshape(-1), type=pa.from_numpy_dtype(np.dtype(spec["dtype"])))
    if shape == [1]:
        return arr
    for n in reversed(shape):
        arr = pa.FixedSizeListArray.from_arrays(arr, n)
    return arr


class _StatsAccumulator:
    """Running min / max / mean / std per feature (images: per channel in [0, 1])."""

    def __init__(self):
        self.n: int = 0
        self.s1 = self.s2 = self.lo = self.hi = None
        self.values: list[np.ndarray] = []  # numeric features only: exact quantiles

    def add(self, x: np.ndarray, image: bool):
        count = x.shape[0]
        if image:
            # (T, H, W, C) -> samples of C channels in [0, 1]; a spatial stride keeps it cheap.
            x = x[:, ::4, ::4].reshape(-1, x.shape[-1]).astype(np.float64) / 255.0
        else:
            x = x.reshape(count, -1).astype(np.float64)
            self.values.append(x)
        s1, s2, lo, hi = x.sum(0), (x * x).sum(0), x.min(0), x.max(0)
        if self.s1 is None:
            self.s1, self.s2, self.lo, self.hi, self.rows = s1, s2, lo, hi, 0
        else:
            self.s1, self.s2 = self.s1 + s1, self.s2 + s2
            self.lo, self.hi = np.minimum(self.lo, lo), np.maximum(self.hi, hi)
        self.rows += x.shape[0]
        self.n += count

    def result(self, image: bool) -> dict[str, list]:
        mean = self.s1 / self.rows
        std = np.sqrt(np.maximum(self.s2 / self.rows - mean * mean, 0.0))
        out = {"min": self.lo, "max": self.hi, "mean": mean, "std": std}
        if image:  # LeRobot's layout for image stats: (C, 1, 1).
            out = {k: v.reshape(-1, 1, 1) for k, v in out.items()}
        else:
            allv = np.concatenate(self.values, 0)
            out["q01"], out["q99"] = np.quantile(allv, 0.01, 0), np.quantile(allv, 0.99, 0)
        res = {k: np.asarray(v).tolist() for k, v in out.items()}
        res["count"] = [int(self.n)]
        return res


class LeRobotWriter:
    """Writes episodes to a new LeRobot dataset directory.

    Args:
      root: dataset directory (created; must not already hold a dataset).
      fps: frames per second of the recording (timestamps are frame_index / fps).
      features: LeRobot feature specs of the per-frame data, e.g.
        `{"image": {"dtype": "image", "shape": (256, 256, 3), "names": ["height", "width",
        "channel"]}, "state": {"dtype": "float32", "shape": (8,), "names": ["state"]},
        "actions": {"dtype": "float32", "shape": (7,), "names": ["actions"]}}`.
        The standard columns (timestamp, frame_index, ...) are added automatically.
        Only `image` (PNG in parquet) image features can be written; `video` is read only.
      robot_type: free text recorded in info.json (e.g. "panda").
      version: "v2.1" (one parquet file per episode) or "v3.0" (one file for all episodes).
      encode_threads: threads encoding PNGs (Pillow releases the GIL while encoding).
      source: optional JSON-able record of what produced the data, written to info.json
        under "driftjax_source" (LeRobot ignores keys it does not know); the tabletop
        generator records its demonstrator's version there (`source_of`).

    Usage: `w.add_episode({"image": (T,H,W,3) uint8, "state": (T,8) float32, ...}, task)`
    for each episode, then `w.close()` (or use it as a context manager) to write meta/.
    """

    def __init__(
        self,
        root: str | os.PathLike,
        *,
        fps: int,
        features: Mapping[str, Mapping[str, Any]],
        robot_type: str,
        version: str = V21,
        encode_threads: int = 4,
        source: Mapping[str, Any] | None = None,
    ):
        if version not in (V21, V30):
            raise ValueError(f"version must be {V21!r} or {V30!r}, got {version!r}")
        self.root = Path(root)
        if (self.root / "meta" / "info.json").exists():
            raise FileExistsError(f"{self.root} already holds a dataset (meta/info.json)")
        self.fps, self.robot_type, self.version = int(fps), str(robot_type), version
        self.source = None if source is None else json.loads(json.dumps(dict(source)))  # fails now if not JSON-able
        self.features: dict[str, dict[str, Any]] = {}
        for key, spec in features.items():
            if key in STANDARD_FEATURES:
                continue
            dtype = spec.get("dtype")
            if dtype == "video":
                raise NotImplementedError(
                    f"feature {key!r}: writing video features is not supported; use dtype 'image'"
                )
            if dtype != "image":
                np.dtype(dtype)  # raises on an unknown dtype
            if dtype == "image" and (len(spec["shape"]) != 3 or spec["shape"][-1] != 3):
                raise ValueError(f"feature {key!r}: image shape must be (H, W, 3), got {spec['shape']}")
            self.features[key] = {
                "dtype": dtype,
                "shape": [int(n) for n in spec["shape"]],
                "names": spec.get("names"),
            }
        self._schema = pa.schema(
            [(k, _arrow_type(s)) for k, s in self.features.items()]
            + [(k, _arrow_type(s)) for k, s in STANDARD_FEATURES.items()],
            metadata={
                "huggingface": json.dumps(
                    {
                        "info": {
                            "features": {
                                k: _hf_feature(s)
                                for k, s in {**self.features, **STANDARD_FEATURES}.items()
                            }
                        }
                    }
                )
            },
        )
        self._tasks: dict[str, int] = {}
        self._episodes: list[dict[str, Any]] = []
        self._episode_stats: list[dict[str, Any]] = []
        self._stats = {k: _StatsAccumulator() for k in self.features}
        self._frames = 0
        self._v3_writer: pq.ParquetWriter | None = None
        self._closed = False
        self._pool = (
            concurrent.futures.ThreadPoolExecutor(encode_threads, thread_name_prefix="driftjax-png")
            if encode_threads > 1
            else None
        )
        self.root.mkdir(parents=True, exist_ok=True)

    # -- writing -----------------------------------------------------------------------
    def _check_frames(self, frames: Mapping[str, np.ndarray]) -> int:
        missing = sorted(set(self.features) - set(frames))
        extra = sorted(set(frames) - set(self.features))
        if missing or extra:
            raise ValueError(f"episode frames: missing keys {missing}, unexpected keys {extra}")
        lengths = {k: len(v) for k, v in frames.items()}
        if len(set(lengths.values())) != 1:
            raise ValueError(f"episode frames have different lengths: {lengths}")
        t = next(iter(lengths.values()))
        if t == 0:
            raise ValueError("an episode needs at least one frame")
        for key, spec in self.features.items():
            x = np.asarray(frames[key])
            want = tuple(spec["shape"]) if spec["shape"] != [1] else ()
            got = x.shape[1:]
            if got != want and not (want == () and got == (1,)):
                raise ValueError(f"feature {key!r}: per-frame shape {got}, declared {tuple(spec['shape'])}")
            if spec["dtype"] == "image":
                if x.dtype != np.uint8:
                    raise ValueError(f"feature {key!r}: images must be uint8, got {x.dtype}")
            elif np.issubdtype(x.dtype, np.floating) and not np.all(np.isfinite(x)):
                raise ValueError(f"feature {key!r}: NaN or inf in the episode")
        return t

    def add_episode(self, frames: Mapping[str, np.ndarray], task: str) -> int:
        """Appends one episode; returns its episode_index.

        Args:
          frames: one array per feature with a leading time axis T, e.g. "image" (T,H,W,3)
            uint8, "state" (T,8) float32, "actions" (T,7) float32.
          task: the language instruction (becomes the prompt).
        """
        if self._closed:
            raise RuntimeError("writer is closed")
        t = self._check_frames(frames)
        ep = len(self._episodes)
        task_index = self._tasks.setdefault(str(task), len(self._tasks))
        columns: dict[str, pa.Array] = {}
        ep_stats: dict[str, Any] = {}
        for key, spec in self.features.items():
            x = np.asarray(frames[key])
            image = spec["dtype"] == "image"
            if image:
                pngs = self._pool.map(_encode_png, x) if self._pool else map(_encode_png, x)
                columns[key] = pa.array([{"bytes": b, "path": None} for b in pngs], type=_arrow_type(spec))
            else:
                x = x.astype(spec["dtype"]).reshape((t, *spec["shape"]))
                columns[key] = _arrow_column(x, spec)
            self._stats[key].add(x, image)
            acc = _StatsAccumulator()
            acc.add(x, image)
            ep_stats[key] = acc.result(image)
        frame_index = np.arange(t, dtype=np.int64)
        columns["timestamp"] = pa.array((frame_index / self.fps).astype(np.float32))
        columns["frame_index"] = pa.array(frame_index)
        columns["episode_index"] = pa.array(np.full(t, ep, np.int64))
        columns["index"] = pa.array(self._frames + frame_index)
        columns["task_index"] = pa.array(np.full(t, task_index, np.int64))
        table = pa.Table.from_arrays([columns[f.name] for f in self._schema], schema=self._schema)
        if self.version == V21:
            path = self.root / V21_DATA_PATH.format(episode_chunk=ep // CHUNKS_SIZE, episode_index=ep)
            path.parent.mkdir(parents=True, exist_ok=True)
            pq.write_table(table, path)
        else:
            if self._v3_writer is None:
                path = self.root / V30_DATA_PATH.format(chunk_index=0, file_index=0)
                path.parent.mkdir(parents=True, exist_ok=True)
                self._v3_writer = pq.ParquetWriter(path, self._schema)
            self._v3_writer.write_table(table)  # one row group per episode
        self._episodes.append(
            {"episode_index": ep, "tasks": [str(task)], "length": t, "from": self._frames}
        )
        self._episode_stats.append({"episode_index": ep, "stats": ep_stats})
        self._frames += t
        return ep

    # -- metadata ----------------------------------------------------------------------
    def _info(self) -> dict[str, Any]:
        n_ep = len(self._episodes)
        info: dict[str, Any] = {
            "codebase_version": self.version,
            "robot_type": self.robot_type,
            "total_episodes": n_ep,
            "total_frames": self._frames,
            "total_tasks": len(self._tasks),
        }
        if self.version == V21:
            info.update(
                total_videos=0,
                total_chunks=max(1, math.ceil(n_ep / CHUNKS_SIZE)),
                chunks_size=CHUNKS_SIZE,
                fps=self.fps,
                splits={"train": f"0:{n_ep}"},
                data_path=V21_DATA_PATH,
                video_path=V21_VIDEO_PATH,
            )
        else:
            info.update(
                chunks_size=CHUNKS_SIZE,
                data_files_size_in_mb=100,
                video_files_size_in_mb=500,
                fps=self.fps,
                splits={"train": f"0:{n_ep}"},
                data_path=V30_DATA_PATH,
                video_path=V30_VIDEO_PATH,
            )
        feats = {}
        for key, spec in self.features.items():
            feats[key] = dict(spec)
        for key, spec in STANDARD_FEATURES.items():
            feats[key] = dict(spec)
        info["features"] = feats
        if self.source is not None:
            info[SOURCE_KEY] = self.source
        return info

    def close(self) -> Path:
        """Writes meta/ and finishes the data files; returns the dataset root."""
        if self._closed:
            return self.root
        if not self._episodes:
            raise ValueError("no episodes were added")
        self._closed = True
        self._shutdown()
        meta = self.root / "meta"
        meta.mkdir(parents=True, exist_ok=True)
        (meta / "info.json").write_text(json.dumps(self._info(), indent=2))
        stats = {k: acc.result(self.features[k]["dtype"] == "image") for k, acc in self._stats.items()}
        (meta / "stats.json").write_text(json.dumps(stats, indent=2))
        tasks = sorted(self._tasks.items(), key=lambda kv: kv[1])
        if self.version == V21:
            with open(meta / "tasks.jsonl", "w") as f:
                for task, i in tasks:
                    f.write(json.dumps({"task_index": i, "task": task}) + "\n")
            with open(meta / "episodes.jsonl", "w") as f:
                for e in self._episodes:
                    f.write(json.dumps({k: e[k] for k in ("episode_index", "tasks", "length")}) + "\n")
            with open(meta / "episodes_stats.jsonl", "w") as f:
                for e in self._episode_stats:
                    f.write(json.dumps(e) + "\n")
        else:
            pq.write_table(
                pa.table(
                    {
                        "task_index": pa.array([i for _, i in tasks], pa.int64()),
                        "task": pa.array([t for t, _ in tasks], pa.string()),
                    }
                ),
                meta / "tasks.parquet",
            )
            self._write_v3_episodes(meta)
        return self.root

    def _write_v3_episodes(self, meta: Path):
        n = len(self._episodes)
        cols: dict[str, pa.Array] = {
            "episode_index": pa.array([e["episode_index"] for e in self._episodes], pa.int64()),
            "tasks": pa.array([e["tasks"] for e in self._episodes], pa.list_(pa.string())),
            "length": pa.array([e["length"] for e in self._episodes], pa.int64()),
            "data/chunk_index": pa.array(np.zeros(n, np.int64)),
            "data/file_index": pa.array(np.zeros(n, np.int64)),
            "dataset_from_index": pa.array([e["from"] for e in self._episodes], pa.int64()),
            "dataset_to_index": pa.array([e["from"] + e["length"] for e in self._episodes], pa.int64()),
        }
        for key, spec in self.features.items():
            if spec["dtype"] == "image":
                continue
            for stat in ("min", "max", "mean", "std"):
                cols[f"stats/{key}/{stat}"] = pa.array(
                    [np.ravel(e["stats"][key][stat]).tolist() for e in self._episode_stats],
                    pa.list_(pa.float64()),
                )
            cols[f"stats/{key}/count"] = pa.array(
                [e["stats"][key]["count"] for e in self._episode_stats], pa.list_(pa.int64())
            )
        cols["meta/episodes/chunk_index"] = pa.array(np.zeros(n, np.int64))
        cols["meta/episodes/file_index"] = pa.array(np.zeros(n, np.int64))
        path = self.root / V30_EPISODES_PATH.format(chunk_index=0, file_index=0)
        path.parent.mkdir(parents=True, exist_ok=True)
        pq.write_table(pa.table(cols), path)

    def _shutdown(self):
        if self._v3_writer is not None:
            self._v3_writer.close()
            self._v3_writer = None
        if self._pool is not None:
            self._pool.shutdown()
            self._pool = None

    def __enter__(self) -> LeRobotWriter:
        return self

    def __exit__(self, exc_type, exc, tb):
        if exc_type is None:
            self.close()
        else:
            self._shutdown()


# ---------------------------------------------------------------------------------------
# Reading
# ---------------------------------------------------------------------------------------


@dataclasses.dataclass(frozen=True)
class EpisodeInfo:
    """One episode: its frames are rows `start .. start + length - 1` of the dataset."""

    index: int
    length: int
    start: int
    task: str
    file: str  # data file (relative to the root) holding the episode's rows


def _read_json(path: Path) -> Any:
    try:
        return json.loads(path.read_text())
    except FileNotFoundError:
        raise DatasetError(f"{path}: file is missing") from None
    except json.JSONDecodeError as e:
        raise DatasetError(f"{path}: not valid JSON ({e})") from None


def read_info(root: str | os.PathLike) -> dict[str, Any]:
    """meta/info.json of the dataset at `root`, checked for `fps` and `features`."""
    path = Path(root) / "meta" / "info.json"
    info = _read_json(path)
    for key in ("fps", "features"):
        if key not in info:
            raise DatasetError(f"{path}: no {key!r} entry")
    return info


def _read_jsonl(path: Path) -> list[dict[str, Any]]:
    if not path.exists():
        raise DatasetError(f"{path}: file is missing")
    rows = []
    for n, line in enumerate(path.read_text().splitlines(), 1):
        if line.strip():
            try:
                rows.append(json.loads(line))
            except json.JSONDecodeError as e:
                raise DatasetError(f"{path}: line {n} is not valid JSON ({e})") from None
    return rows


def _episode_fields(row: Mapping[str, Any], where: Path) -> tuple[int, int]:
    try:
        return int(row["episode_index"]), int(row["length"])
    except (KeyError, TypeError, ValueError):
        raise DatasetError(f"{where}: episode entry {dict(row)!r} lacks an integer 'episode_index' or 'length'") from None


def _read_parquet(path: Path, columns: list[str] | None = None) -> pa.Table:
    if not path.exists():
        raise DatasetError(f"{path}: file is missing")
    try:
        return pq.read_table(path, columns=columns)
    except (pa.ArrowInvalid, OSError) as e:
        raise DatasetError(f"{path}: cannot read parquet ({e})") from None


def _numeric(col: pa.ChunkedArray, shape: tuple[int, ...], where: str, name: str) -> np.ndarray:
    """A (possibly nested-list) numeric column -> (rows, *shape) numpy, checking every row."""
    arr = col.combine_chunks() if isinstance(col, pa.ChunkedArray) else col
    rows = len(arr)
    if arr.null_count:
        raise DatasetError(f"{where}: column {name!r} has {arr.null_count} null rows")
    depth_shape: list[int] = []
    while pa.types.is_list(arr.type) or pa.types.is_large_list(arr.type) or pa.types.is_fixed_size_list(arr.type):
        lengths = pc.list_value_length(arr).to_numpy(zero_copy_only=False)
        if len(lengths) and (lengths.min() != lengths.max()):
            bad = int(np.nonzero(lengths != np.bincount(lengths).argmax())[0][0])
            raise DatasetError(
                f"{where}: column {name!r} has rows of different lengths "
                f"(row {bad} of a level has {lengths[bad]} values), declared shape {list(shape)}"
            )
        depth_shape.append(int(lengths[0]) if len(lengths) else 0)
        arr = arr.flatten()
        if arr.null_count:
            raise DatasetError(f"{where}: column {name!r} has null values")
    values = arr.to_numpy(zero_copy_only=False)
    want = tuple(shape)
    got = tuple(depth_shape)
    if got != want and not (want == (1,) and got == ()) and not (math.prod(got) == math.prod(want) and len(got) == 1):
        raise DatasetError(f"{where}: column {name!r} has per-frame shape {list(got)}, declared {list(want)}")
    return values.reshape((rows, *want))


def _struct_bytes(col: pa.ChunkedArray, where: str, name: str) -> pa.Array:
    """An image column (struct {bytes, path} or plain binary) -> a LargeBinary array."""
    arr = col.combine_chunks() if isinstance(col, pa.ChunkedArray) else col
    if pa.types.is_struct(arr.type):
        if arr.type.get_field_index("bytes") < 0:
            raise DatasetError(f"{where}: image column {name!r} is a struct without a 'bytes' field")
        arr = arr.field("bytes")
    if not (pa.types.is_binary(arr.type) or pa.types.is_large_binary(arr.type)):
        raise DatasetError(f"{where}: image column {name!r} has type {arr.type}, expected PNG bytes")
    if arr.null_count:
        raise DatasetError(f"{where}: image column {name!r} has {arr.null_count} rows without bytes")
    return arr.cast(pa.large_binary())


class LeRobotDataset:
    """A validated, in-memory view of a LeRobot v2.x / v3.0 dataset directory.

    Everything is checked when it is opened; a malformed dataset raises `DatasetError`
    naming the file and the problem: a missing file or column, per-frame shapes that differ
    from meta/info.json, NaN/inf values, an episode with fewer (or more) rows than its
    declared length, frame indices that are not 0..T-1, or an episode shorter than
    `min_episode_length`.

    Args:
      root: the dataset directory.
      min_episode_length: episodes shorter than this are an error.
      keys: features to load (default: all); the others are not read or checked, which
        saves RAM when a dataset carries cameras the policy does not use.

    Attributes:
      root, version ("v2.1" / "v3.0" / ...), fps, info (meta/info.json), features
        (name -> spec of the loaded features, without the standard columns), tasks (list,
        by task_index),
        episodes (list of EpisodeInfo, rows of an episode are contiguous), num_frames.
      episode_index, frame_index, task_index: (num_frames,) int64 arrays.

    Frames are ordered by (episode_index, frame_index); `numeric(key)` returns a feature
    for all frames, `image(key, i)` decodes one camera frame.
    """

    def __init__(
        self,
        root: str | os.PathLike,
        *,
        min_episode_length: int = 1,
        keys: Sequence[str] | None = None,
    ):
        self.root = Path(root)
        info_path = self.root / "meta" / "info.json"
        self.info: dict[str, Any] = read_info(self.root)
        self.version = str(self.info.get("codebase_version", ""))
        self.fps = float(self.info["fps"])
        declared = {k: v for k, v in self.info["features"].items() if k not in STANDARD_FEATURES}
        if keys is not None:
            unknown = sorted(set(keys) - set(declared))
            if unknown:
                raise DatasetError(f"{info_path}: no feature(s) {unknown}; declared: {sorted(declared)}")
            declared = {k: v for k, v in declared.items() if k in set(keys)}
        self.features = declared
        for key, spec in self.features.items():
            if "dtype" not in spec or "shape" not in spec:
                raise DatasetError(f"{info_path}: feature {key!r} lacks 'dtype' or 'shape'")
        self.min_episode_length = int(min_episode_length)
        self._numeric: dict[str, np.ndarray] = {}
        self._images: dict[str, pa.Array] = {}
        self._video_keys = [k for k, s in self.features.items() if s["dtype"] == "video"]
        # key -> {episode_index: (video file, timestamp of the episode's first frame in it)}
        self._video_ref: dict[str, dict[int, tuple[str, float]]] = {}
        if self.version.startswith("v2."):
            self._load_v2()
        elif self.version.startswith("v3."):
            self._load_v3()
        else:
            raise DatasetError(
                f"{info_path}: codebase_version {self.version!r} is not supported (v2.0, v2.1, v3.0)"
            )
        for key in self._video_keys:  # fail now, naming the column, if videos can't be decoded
            refs = self._video_ref.get(key)
            path = next(iter(refs.values()))[0] if refs else str(self.root / "videos")
            video_lib.require_video_backend(key, path)

    # -- loading -----------------------------------------------------------------------
    @property
    def camera_keys(self) -> list[str]:
        """Image and video features, in info.json order."""
        return [k for k, s in self.features.items() if _is_image(s)]

    @property
    def num_frames(self) -> int:
        return int(self.episode_index.shape[0])

    @property
    def num_episodes(self) -> int:
        return len(self.episodes)

    def _load_v2(self):
        meta = self.root / "meta"
        try:
            tasks = {int(r["task_index"]): str(r["task"]) for r in _read_jsonl(meta / "tasks.jsonl")}
        except (KeyError, TypeError, ValueError) as e:
            raise DatasetError(f"{meta / 'tasks.jsonl'}: every line needs 'task_index' and 'task' ({e!r})") from None
        self.tasks = [tasks[i] for i in sorted(tasks)]
        eps = sorted(_read_jsonl(meta / "episodes.jsonl"), key=lambda r: _episode_fields(r, meta / "episodes.jsonl"))
        if not eps:
            raise DatasetError(f"{meta / 'episodes.jsonl'}: no episodes")
        template = self.info.get("data_path", V21_DATA_PATH)
        chunks = int(self.info.get("chunks_size", CHUNKS_SIZE))
        vtemplate = self.info.get("video_path") or V21_VIDEO_PATH
        parts = []
        for r in eps:
            e, length = _episode_fields(r, meta / "episodes.jsonl")
            rel = template.format(episode_chunk=e // chunks, episode_index=e)
            ep_tasks = r.get("tasks") or []
            task = str(ep_tasks[0]) if ep_tasks else ""
            parts.append(self._load_file(rel, [(e, length, task)]))
            for key in self._video_keys:
                vrel = vtemplate.format(episode_chunk=e // chunks, video_key=key, episode_index=e)
                self._video_ref.setdefault(key, {})[e] = (str(self.root / vrel), 0.0)
        self._assemble(parts)

    def _load_v3(self):
        meta = self.root / "meta"
        table = _read_parquet(meta / "tasks.parquet")
        tt = table.to_pydict()
        # LeRobot writes the task strings as the pandas index of the table: a column named
        # after the index ("task") or, unnamed, the one pandas' metadata lists.
        pandas_meta = json.loads((table.schema.metadata or {}).get(b"pandas", b"{}"))
        index_cols = [c for c in pandas_meta.get("index_columns", []) if isinstance(c, str)]
        task_col = next((c for c in ("task", *index_cols, "__index_level_0__") if c in tt), None)
        if task_col is None or "task_index" not in tt:
            raise DatasetError(f"{meta / 'tasks.parquet'}: needs columns 'task' and 'task_index'")
        tasks = dict(zip((int(i) for i in tt["task_index"]), (str(t) for t in tt[task_col])))
        self.tasks = [tasks[i] for i in sorted(tasks)]
        ep_files = sorted((meta / "episodes").glob("chunk-*/file-*.parquet"))
        if not ep_files:
            raise DatasetError(f"{meta / 'episodes'}: no episode metadata files (chunk-*/file-*.parquet)")
        rows: list[dict[str, Any]] = []
        need = ["episode_index", "length", "data/chunk_index", "data/file_index"]
        for f in ep_files:
            t = _read_parquet(f)
            missing = [c for c in need if c not in t.column_names]
            if missing:
                raise DatasetError(f"{f}: missing column(s) {missing}")
            cols = need + [c for c in t.column_names if c == "tasks" or c.startswith("videos/")]
            rows.extend(t.select(cols).to_pylist())
        rows.sort(key=lambda r: int(r["episode_index"]))
        template = self.info.get("data_path", V30_DATA_PATH)
        vtemplate = self.info.get("video_path") or V30_VIDEO_PATH
        by_file: dict[str, list[tuple[int, int, str]]] = {}
        for r in rows:
            rel = template.format(chunk_index=int(r["data/chunk_index"]), file_index=int(r["data/file_index"]))
            ep_tasks = r.get("tasks") or []
            by_file.setdefault(rel, []).append(
                (int(r["episode_index"]), int(r["length"]), str(ep_tasks[0]) if ep_tasks else "")
            )
            for key in self._video_keys:
                try:
                    c, fi = int(r[f"videos/{key}/chunk_index"]), int(r[f"videos/{key}/file_index"])
                    t0 = float(r[f"videos/{key}/from_timestamp"])
                except (KeyError, TypeError):
                    raise DatasetError(
                        f"{ep_files[0].parent.parent}: episode {r['episode_index']} has no "
                        f"videos/{key}/(chunk_index|file_index|from_timestamp) entries"
                    ) from None
                vrel = vtemplate.format(video_key=key, chunk_index=c, file_index=fi)
                self._video_ref.setdefault(key, {})[int(r["episode_index"])] = (str(self.root / vrel), t0)
        self._assemble([self._load_file(rel, eps) for rel, eps in by_file.items()])

    def _load_file(self, rel: str, episodes: list[tuple[int, int, str]]) -> dict[str, Any]:
        """Reads and validates one data file holding `episodes` [(index, length, task)]."""
        path = self.root / rel
        where = str(path)
        if not path.exists():
            raise DatasetError(f"{where}: file is missing")
        try:
            present = set(pq.read_schema(path).names)
        except (pa.ArrowInvalid, OSError) as e:
            raise DatasetError(f"{where}: cannot read parquet ({e})") from None
        stored = [k for k, s in self.features.items() if s["dtype"] != "video"]
        required = stored + ["episode_index", "frame_index"]
        missing = [c for c in required if c not in present]
        if missing:
            raise DatasetError(f"{where}: missing column(s) {missing} (declared in meta/info.json)")
        # Only the columns in use are read: other cameras can be most of a file.
        table = _read_parquet(path, required + (["task_index"] if "task_index" in present else []))
        ep_col = _numeric(table.column("episode_index"), (1,), where, "episode_index")[:, 0].astype(np.int64)
        fr_col = _numeric(table.column("frame_index"), (1,), where, "frame_index")[:, 0].astype(np.int64)
        order = np.lexsort((fr_col, ep_col))
        ep_col, fr_col = ep_col[order], fr_col[order]
        take = pa.array(order)
        out: dict[str, Any] = {"file": rel, "episode_index": ep_col, "frame_index": fr_col, "episodes": []}
        if "task_index" in table.column_names:
            out["task_index"] = _numeric(table.column("task_index"), (1,), where, "task_index")[order, 0]
        for key in stored:
            spec = self.features[key]
            if spec["dtype"] == "image":
                data = _struct_bytes(table.column(key), where, key).take(take)
                self._check_image_shape(data, spec, where, key)
                out[key] = data
            else:
                x = _numeric(table.column(key), tuple(spec["shape"]), where, key)[order]
                if np.issubdtype(x.dtype, np.floating):
                    bad = ~np.isfinite(x.reshape(len(x), -1)).all(1)
                    if bad.any():
                        i = int(np.nonzero(bad)[0][0])
                        raise DatasetError(
                            f"{where}: column {key!r} has NaN or inf in {int(bad.sum())} frame(s), "
                            f"first at episode {ep_col[i]} frame {fr_col[i]}"
                        )
                out[key] = x
        counts = dict(zip(*np.unique(ep_col, return_counts=True)))
        declared = {e for e, _, _ in episodes}
        extra = sorted(set(int(e) for e in counts) - declared)
        if extra:
            raise DatasetError(f"{where}: holds rows of episode(s) {extra[:5]} not listed in the episode metadata")
        pos = 0
        for e, length, task in sorted(episodes):
            got = int(counts.get(e, 0))
            if got != length:
                raise DatasetError(
                    f"{where}: episode {e} has {got} frames but the episode metadata declares {length}"
                    + (" (episode shorter than expected)" if got < length else "")
                )
            if length < self.min_episode_length:
                raise DatasetError(
                    f"{where}: episode {e} has {length} frames, shorter than the required minimum "
                    f"of {self.min_episode_length}"
                )
            if not np.array_equal(fr_col[pos : pos + length], np.arange(length)):
                raise DatasetError(f"{where}: episode {e} frame_index is not 0..{length - 1} (frames missing or repeated)")
            out["episodes"].append((e, length, task))
            pos += length
        return out

    def _check_image_shape(self, data: pa.Array, spec: Mapping[str, Any], where: str, key: str):
        # Decoding every frame at open would cost seconds; the first frame of each file
        # catches a wrong resolution, and `image()` checks every frame it decodes.
        if len(data) == 0:
            return
        img = self._decode(data[0].as_py(), where, key)
        if list(img.shape[:2]) != _image_hw(spec):
            raise DatasetError(
                f"{where}: image column {key!r} holds {list(img.shape)} frames, declared {list(spec['shape'])}"
            )

    @staticmethod
    def _decode(data: bytes, where: str, key: str) -> np.ndarray:
        try:
            return decode_image(data)
        except Exception as e:  # noqa: BLE001 (Pillow raises several types)
            raise DatasetError(f"{where}: image column {key!r} has undecodable bytes ({e})") from None

    def _assemble(self, parts: list[dict[str, Any]]):
        # Parts arrive ordered by their first episode (v2: one episode each; v3: files in
        # the order of the sorted episode table), which fixes the row order.
        episodes, start = [], 0
        for p in parts:
            for e, length, task in p["episodes"]:
                episodes.append(EpisodeInfo(index=e, length=length, start=start, task=task, file=p["file"]))
                start += length
        self.episodes = episodes
        self.episode_index = np.concatenate([p["episode_index"] for p in parts])
        self.frame_index = np.concatenate([p["frame_index"] for p in parts])
        self._file_of_frame = np.concatenate(
            [np.full(len(p["episode_index"]), i, np.int32) for i, p in enumerate(parts)]
        )
        self._files = [p["file"] for p in parts]
        task_of_ep = {ep.index: ep.task for ep in episodes}
        if all("task_index" in p for p in parts):
            self.task_index = np.concatenate([p["task_index"] for p in parts]).astype(np.int64)
            bad = (self.task_index < 0) | (self.task_index >= len(self.tasks))
            if bad.any():
                i = int(np.nonzero(bad)[0][0])
                raise DatasetError(
                    f"{self.root / self._files[self._file_of_frame[i]]}: task_index {self.task_index[i]} "
                    f"is not in the task list ({len(self.tasks)} tasks)"
                )
        else:  # fall back to the episode's first task
            lookup = {t: i for i, t in enumerate(self.tasks)}
            self.task_index = np.array([lookup.get(task_of_ep[int(e)], 0) for e in self.episode_index], np.int64)
        for key, spec in self.features.items():
            if spec["dtype"] == "image":
                self._images[key] = pa.concat_arrays([p[key] for p in parts])
            elif spec["dtype"] != "video":
                self._numeric[key] = np.concatenate([p[key] for p in parts])
        # Episode row of each frame, for chunking: start/end of the episode per frame.
        lengths = np.array([ep.length for ep in episodes])
        starts = np.array([ep.start for ep in episodes])
        self.episode_start = np.repeat(starts, lengths)
        self.episode_end = np.repeat(starts + lengths, lengths)

    # -- access ------------------------------------------------------------------------
    def numeric(self, key: str) -> np.ndarray:
        """Feature `key` for all frames, (num_frames, *shape), in frame order."""
        if key not in self._numeric:
            raise KeyError(f"{key!r} is not a numeric feature; numeric: {sorted(self._numeric)}")
        return self._numeric[key]

    def file_of(self, i: int) -> Path:
        """The data file holding frame `i`."""
        return self.root / self._files[int(self._file_of_frame[i])]

    def image(self, key: str, i: int, size: int | None = None) -> np.ndarray:
        """Camera `key` at frame `i` (row i of the dataset), (H, W, 3) uint8; with `size`,
        resized to (size, size, 3) by `transforms.resize_image` (done on the decoded PIL
        image, saving two copies per frame)."""
        from driftjax.data.transforms import resize_image  # noqa: PLC0415 (no import cycle)

        spec = self.features[key]
        where = self.file_of(i)
        if spec["dtype"] == "video":
            path, t0 = self._video_ref[key][int(self.episode_index[i])]
            img = video_lib.read_video_frame(path, t0 + float(self.frame_index[i]) / self.fps, self.fps, key)
            got = list(img.shape[:2])
        else:
            try:
                img = Image.open(io.BytesIO(self._images[key][int(i)].as_py()))
                img.load()
                if img.mode != "RGB":
                    img = img.convert("RGB")
            except Exception as e:  # noqa: BLE001 (Pillow raises several types)
                raise DatasetError(f"{where}: image column {key!r} has undecodable bytes ({e})") from None
            got = [img.size[1], img.size[0]]
        if got != _image_hw(spec):
            raise DatasetError(
                f"{where}: image column {key!r} frame {int(self.frame_index[i])} of episode "
                f"{int(self.episode_index[i])} is {got + [3]}, declared {list(spec['shape'])}"
            )
        if size is not None:
            return resize_image(img, size)
        return np.asarray(img, np.uint8)

    def prompt(self, i: int) -> str:
        """The task string of frame `i`."""
        return self.tasks[int(self.task_index[i])]

    def __len__(self) -> int:
        return self.num_frames

    def __repr__(self) -> str:
        return (
            f"LeRobotDataset({str(self.root)!r}, version={self.version}, episodes={self.num_episodes}, "
            f"frames={self.num_frames}, features={list(self.features)})"
        )

"""The on-disk training cache: rendered frames, trajectories and per-anchor PDM targets of a split.

For samples ``0 .. count-1`` of a procedural split, at one image size and one anchor vocabulary,
it stores (``.npy`` memory maps in one directory):

- ``history`` (N, 4, H, W, 3) uint8: front-camera frames at t = -1.5 .. 0 s;
- ``future`` (N, 9, H, W, 3) uint8: the expert's true future, t = 0.5 .. 4.5 s;
- ``cf_trajectory`` (N, 8, 3) and ``cf_future`` (N, 9, H, W, 3): a counterfactual trajectory (a
  vocabulary anchor drawn per sample, ``model.evaluation.anchors.counterfactual_anchor``) and the
  renderer's true views driving it;
- ``expert`` (N, 8, 3), ``ego`` (N, 8) (``EgoStatus.to_vector``);
- ``anchor_sims`` (N, A, 5) in ``model.types.SIM_KEYS`` order and ``anchor_pdms`` (N, A): the PDM
  scorer's sub-scores of every anchor (``model.evaluation.anchors.anchor_targets``), the planner's
  simulation targets.

A cache of ``contents="history"`` holds the ``history`` array only: the planner's input frames at the
planner's image size when it differs from the world model's, for a config with one world model.
Everything else (futures, trajectories, PDM targets) is read from the full cache of the same rows at
the world-model size, so no future is rendered or stored at the larger size and no anchor is scored
twice. A cache of ``contents="video"`` holds ``history``, ``future`` and ``cf_future`` (the same
counterfactual anchor as the full cache's row): the planner-size clips the representation world
model trains on where the config has two world models (``simulation_world_model``, the ``paper``
presets: 512x1024 against 256x512); its trajectories and PDM targets too are the full cache's, and
nothing is scored.

Building is parallel (a process pool) and resumable: ``done.npy`` marks finished rows, so an
interrupted build continues where it stopped. ``meta.json`` names what the cache holds; opening a
directory whose meta disagrees with the request is an error rather than a silent mix.
"""

from __future__ import annotations

import hashlib
import json
import multiprocessing
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np
import torch
from tqdm import tqdm

from model.data.generate import make_sample, split_seed
from model.data.sources import as_spec, sample_at, split_size
from model.evaluation.anchors import anchor_targets, counterfactual_anchor
from model.types import NUM_FUTURE_FRAMES, NUM_HISTORY_FRAMES, NUM_POSES, SIM_KEYS

CACHE_VERSION = 1
CONTENTS = ("full", "history", "video")
NUM_SIM_TARGETS = len(SIM_KEYS)
FLUSH_EVERY = 64


@dataclass(frozen=True)
class CacheSpec:
    """What a cache directory holds."""

    split: str
    count: int
    height: int
    width: int
    num_anchors: int
    anchors_sha1: str
    version: int = CACHE_VERSION
    data: str = "procedural"  # model.data.sources.DataSpec: "procedural", "navsim:ROOT", ...
    contents: str = "full"  # "full": every array of array_layout; "history": the history frames only;
    # "video": the history and both futures (no trajectories, no PDM targets)


def anchors_fingerprint(anchors: np.ndarray) -> str:
    """A short content hash of a vocabulary (rounded to 1e-5), stored in the cache's meta."""
    rounded = np.round(np.asarray(anchors, dtype=np.float64), 5)
    return hashlib.sha1(rounded.tobytes()).hexdigest()[:16]


def array_layout(spec: CacheSpec) -> dict[str, tuple[tuple[int, ...], np.dtype]]:
    """Name -> (shape, dtype) of every array of a cache."""
    n, h, w = spec.count, spec.height, spec.width
    history: dict[str, tuple[tuple[int, ...], np.dtype]] = {
        "history": ((n, NUM_HISTORY_FRAMES, h, w, 3), np.dtype(np.uint8))
    }
    if spec.contents == "history":
        return history
    video: dict[str, tuple[tuple[int, ...], np.dtype]] = {
        **history,
        "future": ((n, NUM_FUTURE_FRAMES, h, w, 3), np.dtype(np.uint8)),
        "cf_future": ((n, NUM_FUTURE_FRAMES, h, w, 3), np.dtype(np.uint8)),
    }
    if spec.contents == "video":
        return video
    return {
        **video,
        "cf_trajectory": ((n, NUM_POSES, 3), np.dtype(np.float32)),
        "expert": ((n, NUM_POSES, 3), np.dtype(np.float32)),
        "ego": ((n, 8), np.dtype(np.float32)),
        "anchor_sims": ((n, spec.num_anchors, NUM_SIM_TARGETS), np.dtype(np.float32)),
        "anchor_pdms": ((n, spec.num_anchors), np.dtype(np.float32)),
    }


def render_sample(
    split: str,
    index: int,
    height: int,
    width: int,
    anchors: np.ndarray,
    data: str = "procedural",
    contents: str = "full",
) -> dict[str, np.ndarray]:
    """Every cached array of one sample (generated, rendered and PDM-scored here); with ``contents``
    "history" only its history frames, with "video" its history and both futures (nothing is scored).

    Logged camera frames cannot be re-rendered along another trajectory: for a real source
    (``data`` other than procedural) the counterfactual row is the expert and its logged future.
    """
    sample = make_sample(split, index) if data == "procedural" else sample_at(data, split, index)
    if contents == "history":
        return {"history": sample.history_frames(height, width)}
    expert = sample.expert_trajectory.astype(np.float32)
    if contents != "video":
        anchor_sims, anchor_pdms = anchor_targets(sample, anchors)
    future = sample.future_frames(height, width)
    if data == "procedural":
        cf_trajectory = anchors[counterfactual_anchor(expert, anchors, split_seed(split, index))]
        cf_future = sample.future_frames(height, width, cf_trajectory.astype(np.float64))
    else:
        cf_trajectory, cf_future = expert, future
    video = {"history": sample.history_frames(height, width), "future": future, "cf_future": cf_future}
    if contents == "video":
        return video
    return {
        **video,
        "cf_trajectory": cf_trajectory.astype(np.float32),
        "expert": expert,
        "ego": sample.ego_status.to_vector().astype(np.float32),
        "anchor_sims": anchor_sims,
        "anchor_pdms": anchor_pdms,
    }


_WORKER_STATE: dict = {}


def _init_worker(
    split: str,
    height: int,
    width: int,
    anchors: np.ndarray,
    data: str = "procedural",
    contents: str = "full",
) -> None:
    torch.set_num_threads(1)
    _WORKER_STATE.update(
        split=split, height=height, width=width, anchors=anchors, data=data, contents=contents
    )


def _render_in_worker(index: int) -> tuple[int, dict[str, np.ndarray]]:
    state = _WORKER_STATE
    return index, render_sample(
        state["split"],
        index,
        state["height"],
        state["width"],
        state["anchors"],
        state["data"],
        state["contents"],
    )


class FrameCache:
    """Read access to a built cache directory: ``cache.history[i]`` etc. are memory-mapped arrays."""

    # One memory-mapped array per name of ``array_layout`` (only ``history`` in a history cache).
    history: np.ndarray
    future: np.ndarray
    cf_future: np.ndarray
    cf_trajectory: np.ndarray
    expert: np.ndarray
    ego: np.ndarray
    anchor_sims: np.ndarray
    anchor_pdms: np.ndarray

    def __init__(self, root: str | Path) -> None:
        self.root = Path(root)
        meta_path = self.root / "meta.json"
        if not meta_path.is_file():
            raise FileNotFoundError(f"{meta_path}: missing (build the cache first)")
        self.spec = CacheSpec(**json.loads(meta_path.read_text()))
        done = np.load(self.root / "done.npy")
        if not done.all():
            raise ValueError(f"{self.root}: cache is incomplete ({int(done.sum())}/{len(done)} rows built)")
        for name in array_layout(self.spec):
            setattr(self, name, np.load(self.root / f"{name}.npy", mmap_mode="r"))
        self.anchors = np.load(self.root / "anchors.npy")

    def __len__(self) -> int:
        return self.spec.count


def cache_directory(base: str | Path, spec: CacheSpec) -> Path:
    """The directory of a spec under ``base`` (name carries split, size, count and vocabulary)."""
    name = f"{spec.split}-{spec.count}-{spec.height}x{spec.width}-a{spec.num_anchors}-{spec.anchors_sha1}"
    if spec.data != "procedural":
        name = f"{as_spec(spec.data).key}-{Path(spec.split).stem}-{name.split('-', 1)[1]}"
    if spec.contents != "full":
        name = f"{name}-{spec.contents}"
    return Path(base) / name


def build_frame_cache(
    base: str | Path,
    split: str,
    count: int,
    size: tuple[int, int],
    anchors: np.ndarray,
    workers: int = 2,
    progress: bool = True,
    data: str = "procedural",
    contents: str = "full",
) -> FrameCache:
    """Build (or finish building) the cache of ``split[0:count]`` of ``data`` and open it (a real split:
    at most all its samples). Idempotent. ``contents``: "full", "history" or "video" (see the module)."""
    if contents not in CONTENTS:
        raise ValueError(f"contents must be one of {list(CONTENTS)}, got {contents!r}")
    anchors = np.asarray(anchors, dtype=np.float32)
    data = str(data)
    count = split_size(data, split, count)
    spec = CacheSpec(
        split,
        count,
        size[0],
        size[1],
        len(anchors),
        anchors_fingerprint(anchors),
        data=data,
        contents=contents,
    )
    root = cache_directory(base, spec)
    root.mkdir(parents=True, exist_ok=True)
    meta_path = root / "meta.json"
    if meta_path.is_file():
        existing = CacheSpec(**json.loads(meta_path.read_text()))
        if existing != spec:
            raise ValueError(f"{root}: holds {existing}, asked for {spec}")
    layout = array_layout(spec)
    done_path = root / "done.npy"
    if not done_path.is_file():
        for name, (shape, dtype) in layout.items():
            np.lib.format.open_memmap(root / f"{name}.npy", mode="w+", dtype=dtype, shape=shape).flush()
        np.save(root / "anchors.npy", anchors)
        np.save(done_path, np.zeros(count, dtype=bool))
        meta_path.write_text(json.dumps(asdict(spec), indent=2))
    done = np.load(done_path)
    todo = [int(i) for i in np.flatnonzero(~done)]
    if todo:
        arrays = {name: np.load(root / f"{name}.npy", mmap_mode="r+") for name in layout}
        bar = tqdm(total=count, initial=count - len(todo), desc=f"cache {split}", disable=not progress)

        def store(index: int, row: dict[str, np.ndarray], finished: int) -> None:
            for name, value in row.items():
                arrays[name][index] = value
            done[index] = True
            bar.update(1)
            if finished % FLUSH_EVERY == 0:
                _flush(arrays, done, done_path)

        if workers <= 1:
            _init_worker(split, size[0], size[1], anchors, data, contents)
            for finished, index in enumerate(todo, 1):
                store(*_render_in_worker(index), finished)
        else:
            context = multiprocessing.get_context("spawn")
            initargs = (split, size[0], size[1], anchors, data, contents)
            with context.Pool(workers, _init_worker, initargs) as pool:
                results = pool.imap_unordered(_render_in_worker, todo, chunksize=4)
                for finished, (index, row) in enumerate(results, 1):
                    store(index, row, finished)
        _flush(arrays, done, done_path)
        bar.close()
    return FrameCache(root)


def _flush(arrays: dict[str, np.memmap], done: np.ndarray, done_path: Path) -> None:
    for array in arrays.values():
        array.flush()
    np.save(done_path, done)

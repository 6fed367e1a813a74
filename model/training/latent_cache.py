"""Frozen-VAE latents of a frame cache, on disk: what the world model, planner and rewarder train on.

- ``history`` (N, 2, 16, h, w): ``vae.encode_history`` of the 4 history frames (cached zero chunk);
- ``future`` and ``cf_future`` (F, 3, 16, h, w): ``vae.encode_video`` of the expert's and the
  counterfactual's 9 true future frames, for the first F <= N rows (the world model's targets;
  encoding futures is the costly part on a CPU, so F may be smaller than N). A history-only frame
  cache (the planner-size cache, ``FrameCache`` ``contents="history"``) gives F = 0 and no future
  arrays.

Latents are posterior means times the scaling factor, encoded with the VAE precision the model
serves with (``default_precision``), so training sees what inference computes. The directory name
carries a hash of the VAE weights: a retrained VAE gets a new cache, never stale latents.
Building is resumable in chunks (``done.npy``).
"""

from __future__ import annotations

import hashlib
import json
from pathlib import Path

import numpy as np
import torch
from tqdm import tqdm

from model.presets import FUTURE_LATENT_FRAMES, HISTORY_LATENT_FRAMES, LATENT_CHANNELS
from model.training.frame_cache import FrameCache
from model.vae import frames_to_tensor
from model.worlddrive import WorldDrive, default_precision

ENCODE_BATCH = 8


def vae_fingerprint(model: WorldDrive) -> str:
    """A content hash of the VAE weights."""
    digest = hashlib.sha1()
    for name, tensor in sorted(model.vae.state_dict().items()):
        digest.update(name.encode())
        digest.update(tensor.detach().cpu().float().numpy().tobytes())
    return digest.hexdigest()[:16]


class LatentCache:
    """Memory-mapped latents of a built latent cache directory."""

    def __init__(self, root: str | Path) -> None:
        self.root = Path(root)
        meta_path = self.root / "meta.json"
        if not meta_path.is_file():
            raise FileNotFoundError(f"{meta_path}: missing (build the latent cache first)")
        self.meta = json.loads(meta_path.read_text())
        done = np.load(self.root / "done.npy")
        if not done.all():
            raise ValueError(f"{self.root}: latent cache is incomplete")
        self.history = np.load(self.root / "history.npy", mmap_mode="r")
        if self.future_count:
            self.future = np.load(self.root / "future.npy", mmap_mode="r")
            self.cf_future = np.load(self.root / "cf_future.npy", mmap_mode="r")
        else:  # a history-only cache
            empty = np.zeros((0, *self.history.shape[1:]), dtype=np.float32)
            self.future = self.cf_future = empty

    def __len__(self) -> int:
        return int(self.meta["count"])

    @property
    def future_count(self) -> int:
        return int(self.meta["future_count"])


def build_latent_cache(
    model: WorldDrive,
    frames: FrameCache,
    base: str | Path,
    future_count: int | None = None,
    batch_size: int = ENCODE_BATCH,
    progress: bool = True,
) -> LatentCache:
    """Encode ``frames`` with ``model.vae`` into ``base/<frame cache>-vae<hash>-f<F>`` and open it."""
    count = len(frames)
    future_count = count if future_count is None else min(int(future_count), count)
    if frames.spec.contents == "history":
        future_count = 0
    root = Path(base) / f"{frames.root.name}-vae{vae_fingerprint(model)}-f{future_count}"
    root.mkdir(parents=True, exist_ok=True)
    latent_h, latent_w = frames.spec.height // 8, frames.spec.width // 8
    shapes = {"history": (count, HISTORY_LATENT_FRAMES, LATENT_CHANNELS, latent_h, latent_w)}
    if future_count:
        for name in ("future", "cf_future"):
            shapes[name] = (future_count, FUTURE_LATENT_FRAMES, LATENT_CHANNELS, latent_h, latent_w)
    chunks = [(start, min(start + batch_size, count)) for start in range(0, count, batch_size)]
    done_path = root / "done.npy"
    if not done_path.is_file():
        for name, shape in shapes.items():
            np.lib.format.open_memmap(root / f"{name}.npy", mode="w+", dtype=np.float32, shape=shape).flush()
        np.save(done_path, np.zeros(len(chunks), dtype=bool))
        meta = {"count": count, "future_count": future_count, "frames": frames.root.name}
        (root / "meta.json").write_text(json.dumps(meta, indent=2))
    done = np.load(done_path)
    todo = [i for i in range(len(chunks)) if not done[i]]
    if todo:
        arrays = {name: np.load(root / f"{name}.npy", mmap_mode="r+") for name in shapes}
        previous = (model.vae_bf16, model.network_bf16)
        model.eval()
        model.set_autocast(*default_precision(model.config.preset, model.device))
        bar = tqdm(total=len(chunks), initial=len(chunks) - len(todo), desc="latents", disable=not progress)
        try:
            with torch.inference_mode():
                for chunk in todo:
                    start, stop = chunks[chunk]
                    history = frames_to_tensor(frames.history[start:stop]).to(model.device)
                    arrays["history"][start:stop] = model.vae.encode_history(history).cpu().numpy()
                    if start < future_count:
                        stop_f = min(stop, future_count)
                        for name in ("future", "cf_future"):
                            video = frames_to_tensor(getattr(frames, name)[start:stop_f]).to(model.device)
                            arrays[name][start:stop_f] = model.vae.encode_video(video).cpu().numpy()
                    done[chunk] = True
                    bar.update(1)
                    if chunk % 16 == 0:
                        _flush(arrays, done, done_path)
        finally:
            model.set_autocast(*previous)
            bar.close()
        _flush(arrays, done, done_path)
    return LatentCache(root)


def _flush(arrays: dict[str, np.memmap], done: np.ndarray, done_path: Path) -> None:
    for array in arrays.values():
        array.flush()
    np.save(done_path, done)

"""Export directories and their manifests: what was exported, from which weights, by which versions.

An export directory holds one runtime's graphs and a ``manifest.json`` that records

- ``key``: everything the graphs depend on: the export format version, a SHA-256 digest of the
  model's weights (every tensor of the state dict, name, dtype and shape included) and its config,
  the planner image size, the torch version and ONNX opset that exported them, and the runtime's name
  and version;
- ``files``: the SHA-256 and size of every graph file.

The rule: an export is served only if its manifest parses, its ``key`` equals the key of the model and
runtime now loaded, and every listed file exists with the recorded digest. Anything else (other
weights, another torch or runtime version, a missing, truncated or edited file, no manifest) makes it
stale, and it is rebuilt. The manifest is written last and the directory is swapped in whole
(:func:`publish`), so an export interrupted half way leaves no manifest and is never taken as valid.
"""

from __future__ import annotations

import hashlib
import json
import os
import shutil
import tempfile
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import torch

from model.worlddrive import WorldDrive

FORMAT = "worlddrive-export"
FORMAT_VERSION = 1
MANIFEST_FILE = "manifest.json"
ONNX_OPSET = 17


def weights_digest(model: WorldDrive) -> str:
    """SHA-256 over the model's config and every state-dict tensor (name, dtype, shape, bytes)."""
    digest = hashlib.sha256()
    digest.update(json.dumps(model.config.to_dict(), sort_keys=True, default=str).encode())
    for name, tensor in sorted(model.state_dict().items()):
        value = tensor.detach().cpu().contiguous().reshape(-1)
        digest.update(f"{name}|{value.dtype}|{tuple(value.shape)}|".encode())
        digest.update(value.view(torch.uint8).numpy().tobytes() if value.numel() else b"")
    return digest.hexdigest()


def file_digest(path: Path) -> str:
    digest = hashlib.sha256()
    with path.open("rb") as handle:
        for block in iter(lambda: handle.read(1 << 20), b""):
            digest.update(block)
    return digest.hexdigest()


def export_key(model: WorldDrive, runtime: str, runtime_version: str, weights: str | None = None) -> dict:
    """The identity of an export of ``model`` for ``runtime``: equal keys, interchangeable graphs."""
    return {
        "format": FORMAT,
        "format_version": FORMAT_VERSION,
        "weights_sha256": weights if weights is not None else weights_digest(model),
        "preset": model.config.preset,
        "planner_image_size": list(model.planner_image_size),
        "torch": torch.__version__,
        "onnx_opset": ONNX_OPSET,
        "runtime": runtime,
        "runtime_version": runtime_version,
    }


@dataclass(frozen=True)
class ExportCheck:
    """Whether an export directory may be served, and if not, why."""

    valid: bool
    reason: str


def check_export(directory: Path, key: Mapping[str, Any]) -> ExportCheck:
    """Apply the module's rule to ``directory`` for the expected ``key``."""
    manifest_path = directory / MANIFEST_FILE
    if not manifest_path.is_file():
        return ExportCheck(False, f"no {MANIFEST_FILE} in {directory}")
    try:
        manifest = json.loads(manifest_path.read_text())
        recorded_key, files = manifest["key"], manifest["files"]
    except (OSError, ValueError, KeyError, TypeError) as error:
        return ExportCheck(False, f"unreadable manifest {manifest_path}: {error}")
    changed = sorted(name for name in set(key) | set(recorded_key) if key.get(name) != recorded_key.get(name))
    if changed:
        details = ", ".join(f"{name} {recorded_key.get(name)!r} -> {key.get(name)!r}" for name in changed)
        return ExportCheck(False, f"stale export ({details})")
    for name, entry in files.items():
        path = directory / name
        if not path.is_file():
            return ExportCheck(False, f"missing file {path}")
        if path.stat().st_size != entry.get("size") or file_digest(path) != entry.get("sha256"):
            return ExportCheck(False, f"corrupt file {path} (digest differs from the manifest)")
    return ExportCheck(True, "valid")


def write_manifest(directory: Path, key: Mapping[str, Any], extra: Mapping[str, Any] | None = None) -> None:
    """Record ``key`` and the digest of every other file in ``directory`` (call after writing them)."""
    files = {
        path.name: {"sha256": file_digest(path), "size": path.stat().st_size}
        for path in sorted(directory.iterdir())
        if path.is_file() and path.name != MANIFEST_FILE
    }
    manifest = {"key": dict(key), "files": files, **(dict(extra) if extra else {})}
    (directory / MANIFEST_FILE).write_text(json.dumps(manifest, indent=2) + "\n")


def staging_directory(final: Path) -> Path:
    """A fresh empty directory beside ``final`` to export into before :func:`publish`."""
    final.parent.mkdir(parents=True, exist_ok=True)
    return Path(tempfile.mkdtemp(prefix=f".{final.name}.", dir=final.parent))


def publish(staging: Path, final: Path, key: Mapping[str, Any]) -> None:
    """Replace ``final`` with the finished ``staging`` directory. If another process published a valid
    export of the same key meanwhile, keep that one."""
    staging.chmod(0o755)  # mkdtemp's 0700 would hide the export from other users of the checkpoint
    backup = final.with_name(f".{final.name}.old-{os.getpid()}")
    if final.exists():
        os.replace(final, backup)
    try:
        os.replace(staging, final)
    except OSError:
        if not check_export(final, key).valid:
            raise
        shutil.rmtree(staging, ignore_errors=True)
    shutil.rmtree(backup, ignore_errors=True)


DEFAULT_CACHE_ROOT = Path.home() / ".cache" / "worlddrive" / "export"


def default_export_root(
    model: WorldDrive, checkpoint: str | Path | None, weights: str, cache_root: str | Path | None = None
) -> Path:
    """Where exports live unless told: ``<checkpoint>/export`` when the checkpoint directory is
    writable, else ``<cache_root>/<preset>-<weights digest>`` (default ``~/.cache/worlddrive/export``)."""
    if checkpoint is not None:
        root = Path(checkpoint)
        if root.is_dir() and os.access(root, os.W_OK):
            return root / "export"
    return Path(cache_root or DEFAULT_CACHE_ROOT) / f"{model.config.preset}-{weights[:16]}"

"""The simulation worker's VAE decode on an exported runtime, used only where it is faster.

``WorldDrive.simulate`` ends with the VAE decode of the generated latents (B, 3, 16, h, w) into the
9 future frames; the TA-DiT denoising before it stays in PyTorch. :func:`choose_decoder` exports the
decoder (fp32, dynamic batch axis; same manifest rule as the plan graphs, in ``<root>/<runtime>-decode``),
checks it against PyTorch on seeded latents (max abs difference ``DECODE_TOLERANCE`` on [-1, 1]
frames, so a uint8 pixel moves by at most one level, as batching already may) and times it against
PyTorch, interleaved, at the batch size asked. The fastest that passes decodes; PyTorch otherwise.
"""

from __future__ import annotations

import logging
import statistics
import time
import warnings
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import torch
from torch import nn

from model.export import manifest
from model.export import onnx as onnx_export
from model.export import openvino as openvino_export
from model.worlddrive import WorldDrive

log = logging.getLogger(__name__)

DECODE_TOLERANCE = 1e-4
FUTURE_LATENT_FRAMES = 3
GRAPH = "decoder"


class DecoderStage(nn.Module):
    """latents (B, 3, 16, h, w) scaled -> frames (B, 9, 3, 8h, 8w) in [-1, 1], fp32."""

    def __init__(self, model: WorldDrive) -> None:
        super().__init__()
        self.vae = model.vae
        self.training = False

    def forward(self, latents: torch.Tensor) -> torch.Tensor:
        return self.vae.decode(latents)


def _export(model: WorldDrive, runtime: str, directory: Path) -> None:
    height, width = model.config.world_model_latent_size
    latents = torch.zeros(2, FUTURE_LATENT_FRAMES, 16, height, width, device=model.device)
    onnx_path = directory / f"{GRAPH}.onnx"
    decode_bf16 = model.vae.decode_bf16
    model.vae.decode_bf16 = False
    try:
        with torch.no_grad(), warnings.catch_warnings():
            warnings.simplefilter("ignore")
            torch.onnx.export(
                DecoderStage(model),
                (latents,),
                str(onnx_path),
                dynamo=False,
                opset_version=manifest.ONNX_OPSET,
                input_names=["latents"],
                output_names=["frames"],
                dynamic_axes={"latents": {0: "batch"}, "frames": {0: "batch"}},
            )
    finally:
        model.vae.decode_bf16 = decode_bf16
    if runtime == "openvino":
        import openvino

        converted = openvino.convert_model(str(onnx_path))
        openvino.save_model(converted, str(directory / f"{GRAPH}.xml"), compress_to_fp16=False)
        onnx_path.unlink()


def ensure_decoder_export(model: WorldDrive, runtime: str, root: Path, weights: str | None = None) -> Path:
    """``<root>/<runtime>-decode``, exported first when missing, stale or corrupt."""
    version = onnx_export.runtime_version() if runtime == "onnxruntime" else openvino_export.runtime_version()
    directory = Path(root) / f"{runtime}-decode"
    key = {**manifest.export_key(model, runtime, version, weights), "graphs": GRAPH}
    check = manifest.check_export(directory, key)
    if check.valid:
        return directory
    log.info("exporting the VAE decoder for %s into %s: %s", runtime, directory, check.reason)
    staging = manifest.staging_directory(directory)
    try:
        _export(model, runtime, staging)
        manifest.write_manifest(staging, key)
        manifest.publish(staging, directory, key)
    except BaseException:
        manifest.shutil.rmtree(staging, ignore_errors=True)
        raise
    return directory


def build_decoder(
    model: WorldDrive, runtime: str, root: Path, threads: int | None = None, weights: str | None = None
) -> Callable[[torch.Tensor], torch.Tensor]:
    """A callable latents -> frames on ``runtime`` (``onnxruntime`` or ``openvino``)."""
    directory = ensure_decoder_export(model, runtime, root, weights)
    threads = torch.get_num_threads() if threads is None else int(threads)
    if runtime == "onnxruntime":
        session = onnx_export.session(
            directory / f"{GRAPH}.onnx", threads, onnx_export.default_providers(model.device)
        )

        def run(latents: torch.Tensor) -> torch.Tensor:
            feed = {"latents": latents.detach().to("cpu", torch.float32).contiguous().numpy()}
            return torch.from_numpy(session.run(None, feed)[0]).to(model.device)

        return run
    compiled = openvino_export.compile_ir(
        directory / f"{GRAPH}.xml", threads, openvino_export.default_devices(model.device)
    )
    return openvino_export.SingleGraph(compiled, model.device)


@dataclass
class DecoderChoice:
    name: str
    decode: Callable[[torch.Tensor], torch.Tensor] | None  # None: PyTorch (model.vae.decode)
    candidates: dict[str, dict[str, Any]] = field(default_factory=dict)

    def summary(self) -> str:
        parts = [
            f"{n}: {c.get('status')} {c.get('median_ms', float('nan')):.1f} ms"
            for n, c in self.candidates.items()
        ]
        return f"VAE decode on {self.name}; " + "; ".join(parts)


def choose_decoder(
    model: WorldDrive,
    candidates: Sequence[str] = ("openvino", "onnxruntime"),
    *,
    root: Path,
    batch: int = 1,
    rounds: int = 3,
) -> DecoderChoice:
    """Check and time ``candidates`` against PyTorch (see the module docstring); attach nothing."""
    height, width = model.config.world_model_latent_size
    generator = torch.Generator().manual_seed(0)
    latents = torch.randn(batch, FUTURE_LATENT_FRAMES, 16, height, width, generator=generator).to(
        model.device
    )
    with torch.inference_mode():
        reference = model.vae.decode(latents)
    reports: dict[str, dict[str, Any]] = {"torch": {"status": "ok"}}
    decoders: dict[str, Callable[[torch.Tensor], torch.Tensor]] = {"torch": model.vae.decode}
    weights = manifest.weights_digest(model)
    for name in candidates:
        try:
            decode = build_decoder(model, name, root, weights=weights)
            with torch.inference_mode():
                diff = float((decode(latents) - reference).abs().max())
        except ImportError as error:
            reports[name] = {"status": "missing", "reason": str(error)}
            continue
        except Exception as error:
            log.warning("VAE decode on %s failed to load", name, exc_info=True)
            reports[name] = {"status": "failed_load", "reason": f"{type(error).__name__}: {error}"}
            continue
        if not diff <= DECODE_TOLERANCE:
            reports[name] = {"status": "failed_parity", "reason": f"max abs diff {diff:.2e}"}
            continue
        reports[name] = {"status": "ok", "max_abs_diff": diff}
        decoders[name] = decode
    samples: dict[str, list[float]] = {name: [] for name in decoders}
    with torch.inference_mode():
        for index in range(rounds + 1):
            for name, decode in decoders.items():
                start = time.perf_counter()
                decode(latents)
                if index:
                    samples[name].append((time.perf_counter() - start) * 1e3)
    for name, values in samples.items():
        reports[name]["median_ms"] = statistics.median(values)
    best = min(decoders, key=lambda n: reports[n]["median_ms"])
    reports[best]["status"] = "chosen"
    return DecoderChoice(best, None if best == "torch" else decoders[best], reports)

"""``worlddrive bench load-memory``: peak memory of building the ``paper`` model from CogVideoX weights.

The load runs in a fresh child process that samples its own ``/proc/self/status`` every 5 ms: the
peak resident set (``VmRSS``, what ``ru_maxrss`` reports) and its two parts, anonymous memory
(``RssAnon``: the tensors) and file-backed pages (``RssFile``: mostly the memory-mapped safetensors
files, page cache the kernel can drop). Each is reported against the fp32 size of the loaded model.

Without real weights, ``--fake-layers N`` first writes a zero-filled CogVideoX-2B-shaped directory
(the real VAE, the real transformer config with N blocks, fp16 as CogVideoX-2B ships) and loads the
``paper`` preset with N DiT layers from it. Needs about 1.1x the model's fp32 size in memory.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path
from typing import Any

FIELDS = ("VmRSS", "RssAnon", "RssFile")


def register(cli: Any) -> None:
    parser = cli.add_command(
        "load-memory",
        "peak memory of loading the paper model from a CogVideoX-2B directory (meta + assign=True)",
        run,
        group="bench",
    )
    source = parser.add_mutually_exclusive_group(required=True)
    source.add_argument("--cogvideox", help="a local CogVideoX-2B directory (diffusers layout)")
    source.add_argument(
        "--fake-layers", type=int, help="write a zero-filled CogVideoX-2B-shaped directory with N DiT blocks"
    )
    parser.add_argument("--keep", default=None, help="the fake directory (default: a temp dir)")
    parser.add_argument("--json", action="store_true", help="print the JSON record only")


def _status() -> dict[str, float]:
    values: dict[str, float] = {}
    with open("/proc/self/status") as handle:
        for line in handle:
            key = line.split(":", 1)[0]
            if key in FIELDS:
                values[key] = int(line.split()[1]) / 1024
    return values


def write_fake_cogvideox(root: Path, layers: int) -> None:
    """A CogVideoX-2B-shaped diffusers directory of zeros in fp16 (vae/, transformer/, scheduler/)."""
    import torch
    from diffusers import AutoencoderKLCogVideoX, CogVideoXDDIMScheduler, CogVideoXTransformer3DModel

    from model.presets import COGVIDEOX_SCHEDULER

    def zeros(module: torch.nn.Module) -> None:
        module.to(torch.float16).to_empty(device="cpu")
        for tensor in [*module.parameters(), *module.buffers()]:
            tensor.data.zero_()

    with torch.device("meta"):
        vae = AutoencoderKLCogVideoX(
            block_out_channels=(128, 256, 256, 512),
            layers_per_block=3,
            norm_num_groups=32,
            latent_channels=16,
            scaling_factor=1.15258426,
            sample_height=480,
            sample_width=720,
        )
    zeros(vae)
    vae.save_pretrained(root / "vae")
    del vae
    with torch.device("meta"):
        transformer = CogVideoXTransformer3DModel(
            num_attention_heads=30,
            attention_head_dim=64,
            in_channels=16,
            out_channels=16,
            time_embed_dim=512,
            text_embed_dim=4096,
            num_layers=layers,
            sample_width=90,
            sample_height=60,
            sample_frames=49,
            max_text_seq_length=226,
        )
    zeros(transformer)
    transformer.save_pretrained(root / "transformer")
    CogVideoXDDIMScheduler(**COGVIDEOX_SCHEDULER).save_pretrained(root / "scheduler")


def child(path: str, layers: int | None) -> dict[str, Any]:
    """Load the paper model (``layers`` DiT blocks, None: the preset's) from ``path``; peaks in MB."""
    peaks = dict.fromkeys(FIELDS, 0.0)

    def sample() -> None:
        while True:
            for key, value in _status().items():
                peaks[key] = max(peaks[key], value)
            time.sleep(0.005)

    import torch

    import model.worlddrive as worlddrive
    from model.presets import paper_config

    if layers is not None:
        config = dataclasses.replace(paper_config(), dit_layers=layers)
        worlddrive.get_config = lambda preset: config
    torch.set_num_threads(1)
    threading.Thread(target=sample, daemon=True).start()
    time.sleep(0.05)
    before = _status()
    started = time.perf_counter()
    model = worlddrive.WorldDrive.from_preset("paper", cogvideox_path=path)
    seconds = time.perf_counter() - started
    time.sleep(0.05)
    size = sum(p.numel() * p.element_size() for p in model.parameters()) / 2**20
    record: dict[str, Any] = {
        "dit_layers": model.config.dit_layers,
        "model_fp32_mb": round(size),
        "load_s": round(seconds, 1),
        "before_mb": {key: round(value) for key, value in before.items()},
        "peak_mb": {key: round(value) for key, value in peaks.items()},
    }
    record["peak_over_model"] = {
        key: round((peaks[key] - before[key]) / size, 2) for key in ("VmRSS", "RssAnon")
    }
    return record


def run(args: argparse.Namespace) -> int:
    from tools.bench.machine import cpu_info

    with tempfile.TemporaryDirectory() as scratch:
        if args.cogvideox:
            path, layers = args.cogvideox, None
        else:
            path = args.keep or str(Path(scratch) / "cogvideox")
            if not (Path(path) / "transformer" / "config.json").is_file():
                write_fake_cogvideox(Path(path), args.fake_layers)
            layers = args.fake_layers
        code = (
            "import json, sys; from tools.bench.load_memory import child; "
            f"print(json.dumps(child({path!r}, {layers!r})))"
        )
        done = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=False)
    if done.returncode != 0:
        print(done.stderr[-3000:], file=sys.stderr)
        return 1
    record = json.loads(done.stdout.strip().splitlines()[-1])
    record["source"] = args.cogvideox or f"fake CogVideoX-2B, {args.fake_layers} DiT blocks, fp16 zeros"
    record["machine"] = cpu_info()
    if not args.json:
        print(f"paper model from {record['source']}: {record['dit_layers']} DiT layers, "
              f"{record['model_fp32_mb']} MB fp32, loaded in {record['load_s']} s")  # fmt: skip
        print(f"{'memory':<8} {'before MB':>10} {'peak MB':>9} {'(peak-before)/model':>20}")
        for key in FIELDS:
            ratio = record["peak_over_model"].get(key)
            shown = f"{ratio:.2f}" if ratio is not None else "-"
            print(f"{key:<8} {record['before_mb'][key]:>10} {record['peak_mb'][key]:>9} {shown:>20}")
    print(json.dumps(record))
    return 0

"""Write a WorldDrive model's weights in the authors' release containers (the inverse of
``worlddrive convert authors``), for round-trip tests of the converter and for measuring its memory at
sizes the authors'-code fixtures do not reach.

``python -m tools.parity.authors_format --preset paper --dit-layers 2 --out DIR`` writes
``tadwm_1024.pkl``, ``tadwm_512.pkl``, ``stage2.ckpt``, ``anchors.npy`` and ``cogvideox/`` (VAE and
scheduler) of a randomly initialised model; ``--measure`` then converts them back in a subprocess
and prints a table and JSON of the converter's peak memory against the model's fp32 size.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import torch

from model.convert.authors import DUPLICATES, Source, build_mapping
from model.presets import get_config
from model.world_model import make_scheduler
from model.worlddrive import WorldDrive

LABELS = ("tadwm_1024", "tadwm_512", "stage2")


def _their_dit_key(prefix: str, key: str) -> str:
    return prefix + key.replace("patch_embed.text_proj.", "patch_embed.cond_proj.")


def authors_state_dicts(model: WorldDrive) -> dict[str, dict[str, torch.Tensor]]:
    """The model's tensors under the authors' names, per container (prefixes not yet added)."""
    config = model.config
    empty = {label: Source(label, Path(label), {}) for label in LABELS}
    mapping = build_mapping(config, empty)
    out: dict[str, dict[str, torch.Tensor]] = {label: {} for label in LABELS}
    state = model.state_dict()
    packed: dict[tuple[str, str], dict[str, torch.Tensor]] = {}
    for name, tensor in state.items():
        if name.startswith("world_model.transformer."):
            out["tadwm_1024"][_their_dit_key("transformer.", name[len("world_model.transformer.") :])] = (
                tensor
            )
        elif name.startswith("simulation.world_model.transformer."):
            out["tadwm_512"][
                _their_dit_key("transformer.", name[len("simulation.world_model.transformer.") :])
            ] = tensor
        elif name in mapping:
            label, theirs = mapping[name]
            if isinstance(theirs, tuple):
                packed.setdefault((label, theirs[0]), {})[theirs[1]] = tensor
            else:
                out[label][theirs] = tensor
    for (label, key), parts in packed.items():
        out[label][key] = torch.cat([parts["q"], parts["kv"]])
    for name, tensor in state.items():  # the world models' own encoders and adapters
        if name.startswith("trajectory_encoder."):
            rest = name[len("trajectory_encoder.") :]
            out["tadwm_1024"][_encoder_key("traj_encoder.", rest)] = tensor
    for dup_label, dup_prefix, main_label, main_prefix in DUPLICATES:
        for key, tensor in list(out[main_label].items()):
            if key.startswith(main_prefix) and not (
                dup_label == "tadwm_1024" and dup_prefix == "traj_encoder."
            ):
                out[dup_label][dup_prefix + key[len(main_prefix) :]] = tensor
    anchors = model.anchors.detach().cpu()
    out["stage2"]["trajencoder.traj_vocab"] = anchors
    out["stage2"]["trajencoder_wm.traj_vocab"] = anchors
    return out


def _encoder_key(prefix: str, rest: str) -> str:
    part, index, kind = rest.split(".")
    timm = {"0": "fc1", "2": "norm", "3": "fc2"}[index]
    their_part = {"anchor_encoder": "traj_vocab_encoder", "offset_encoder": "traj_offset_encoder"}[part]
    return f"{prefix}{their_part}.{timm}.{kind}"


def write_release(model: WorldDrive, out: Path) -> dict[str, Path]:
    """Write the authors' files of ``model`` into ``out``; returns the paths by role."""
    out.mkdir(parents=True, exist_ok=True)
    states = authors_state_dicts(model)
    for label in ("tadwm_1024", "tadwm_512"):
        torch.save(
            {"model_state_dict": {"module." + k: v for k, v in states[label].items()}}, out / f"{label}.pkl"
        )
    torch.save(
        {"epoch": 9, "state_dict": {"agent." + k: v for k, v in states["stage2"].items()}},
        out / "stage2.ckpt",
    )
    np.save(out / "anchors.npy", model.anchors.detach().cpu().numpy())
    model.vae.vae.save_pretrained(out / "cogvideox" / "vae")
    make_scheduler(model.config.scheduler).save_pretrained(out / "cogvideox" / "scheduler")
    return {
        "tadwm_1024": out / "tadwm_1024.pkl",
        "tadwm_512": out / "tadwm_512.pkl",
        "stage2": out / "stage2.ckpt",
        "anchors": out / "anchors.npy",
        "cogvideox": out / "cogvideox",
    }


MEASURE = """
import json, sys, threading, time, resource
from pathlib import Path
peak = {"anon": 0}
def sample():
    while True:
        for line in open("/proc/self/status"):
            if line.startswith("RssAnon:"):
                peak["anon"] = max(peak["anon"], int(line.split()[1]) * 1024)
        time.sleep(0.02)
threading.Thread(target=sample, daemon=True).start()
from model.convert.authors import AuthorsFiles, convert_authors
from model.presets import WorldDriveConfig
files, out, config = json.loads(sys.argv[1]), sys.argv[2], WorldDriveConfig.from_dict(json.loads(sys.argv[3]))
start = time.perf_counter()
files = AuthorsFiles(**{k: Path(v) for k, v in files.items()})
convert_authors(files, out, config=config, log=lambda line: None)
print(json.dumps({"seconds": time.perf_counter() - start, "peak_anon": peak["anon"],
                  "peak_rss": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss * 1024}))
"""


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--preset", default="paper-tiny")
    parser.add_argument("--dit-layers", type=int, help="override the TA-DiTs' depth (smaller files)")
    parser.add_argument("--out", required=True, type=Path)
    parser.add_argument("--measure", action="store_true", help="convert back and report peak memory")
    args = parser.parse_args()
    config = get_config(args.preset)
    if args.dit_layers is not None:
        config = dataclasses.replace(config, dit_layers=args.dit_layers)
    with torch.random.fork_rng(devices=[]):
        torch.manual_seed(0)
        model = WorldDrive(config)
    files = write_release(model, args.out / "release")
    fp32_bytes = sum(t.numel() * 4 for t in model.state_dict().values() if t.is_floating_point())
    del model
    if not args.measure:
        return
    from tools.bench.machine import cpu_info

    result = subprocess.run(
        [
            sys.executable,
            "-c",
            MEASURE,
            json.dumps({k: str(v) for k, v in files.items()}),
            str(args.out / "converted"),
            json.dumps(config.to_dict()),
        ],
        capture_output=True,
        text=True,
        check=True,
    )
    measured = json.loads(result.stdout.strip().splitlines()[-1])
    report = {
        "preset": args.preset,
        "dit_layers": config.dit_layers,
        "model_fp32_bytes": fp32_bytes,
        **measured,
        "peak_anon_over_model": measured["peak_anon"] / fp32_bytes,
        "peak_rss_over_model": measured["peak_rss"] / fp32_bytes,
        "machine": cpu_info(),
        "date": time.strftime("%Y-%m-%d"),
    }
    gib = 2**30
    print(
        f"{'model fp32':>14} {'peak anon':>10} {'peak RSS':>10} {'anon/model':>10} {'RSS/model':>10} {'s':>6}"
    )
    anon, rss = measured["peak_anon"] / gib, measured["peak_rss"] / gib
    print(
        f"{fp32_bytes / gib:>10.2f} GiB {anon:>6.2f} GiB {rss:>6.2f} GiB "
        f"{report['peak_anon_over_model']:>10.2f} {report['peak_rss_over_model']:>10.2f} "
        f"{measured['seconds']:>6.1f}"
    )
    print(json.dumps(report))


if __name__ == "__main__":
    main()

"""Convert the authors' released WorldDrive weights (TabGuigui/WorldDrive) into a checkpoint directory.

Inputs, as the authors' code writes them:

- two TA-DWM world models, ``worldtraj_stage1_1024_tadwm.pkl`` (512x1024, behind the planner) and the
  256x512 one (the rewarder's targets): ``torch.save({"model_state_dict": ...})`` of their DeepSpeed
  engine's module, keys ``module.{traj_encoder,adapters,transformer}.*``
  (``ta_dwm/models/diffusion.py`` ``WorldModel``);
- ``worlddrive_stage2_train.ckpt`` (planner + rewarder) and optionally ``worlddrive_stage1_train.ckpt``:
  Lightning checkpoints, ``["state_dict"]`` with keys ``agent.*``
  (``navsim/agents/worlddrive/worlddrive_agent.py`` ``WorldDriveAgent``);
- ``trajectory_anchors_256.npy`` (N, 8, 3), and a CogVideoX-2B directory in diffusers layout (``vae/``,
  ``scheduler/``; its transformer is not read: both DiTs come from the TA-DWM files).

Where a tensor exists in several files, the copy the authors' evaluation uses wins (their
``initialize()``: the planner, its adapter and the rewarder's encoders from the stage-2 checkpoint, the
simulation DiT from the 256x512 ``.pkl``); the other copies are compared with it and every difference is
reported (the adapters' BatchNorm statistics drift in their Lightning runs). Every tensor of every file
is mapped, compared as a duplicate, or on the explicit list of tensors their forward never reads
(``UNUSED``); anything else, a missing target, or a shape that differs is a :class:`ConversionError`
naming it. The model is built on the meta device and loaded with ``assign=True``, so memory peaks near
one fp32 copy of the model (the containers are memory-mapped).

Containers are read with ``torch.load(weights_only=True)``: the TA-DWM files and a Lightning
checkpoint of tensors, numbers and strings load that way. A Lightning checkpoint whose
``hyper_parameters`` hold other Python objects is refused with a message; ``trust_pickle=True`` (the
CLI's ``--trust-pickle``) loads it with ``weights_only=False``, which runs pickled code: only for
files from a source you trust.
"""

from __future__ import annotations

import json
import pickle
import re
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch

from model.checkpoint import write_checkpoint
from model.presets import WorldDriveConfig, get_config
from model.vae import load_pretrained_vae
from model.vocabulary import TrajectoryVocabulary
from model.world_model import load_pretrained_scheduler_config
from model.worlddrive import WorldDrive

CONVERSION_FILE = "conversion.json"
# Tensors in the authors' files that their forward passes never read.
UNUSED = (
    (r"^transformer\.ofs_embedding\.", "CogVideoX-1.5 'ofs' embedding: built, never used in forward"),
    (r"^trajworldmodel\.transformer\.ofs_embedding\.", "CogVideoX-1.5 'ofs' embedding: never used"),
    (r"^trajrefiner\.traj_encoder\.", "TrajWorldRefiner.traj_encoder: built, never used"),
    (r"^trajrefiner\.refine_reward_heads\.[12]\.", "refiner reward heads 1 and 2: no loss, never read"),
)
TIMM_MLP = {"fc1": "0", "norm": "2", "fc2": "3"}  # timm Mlp(norm_layer=LayerNorm) -> layers.Mlp
TIMM_CONV_MLP = {"fc1": "0", "norm": "2", "fc2": "4"}  # timm Mlp(use_conv) -> layers.ConvMlp
TIMM_CONV_MLP_TIMM_ORDER = {"fc1": "0", "norm": "3", "fc2": "4"}  # ConvMlp(timm_dropout=True)


class ConversionError(ValueError):
    """The authors' files cannot be converted; the message names the file and tensor."""


@dataclass(frozen=True)
class AuthorsFiles:
    """The authors' release files a conversion reads."""

    tadwm_1024: Path
    tadwm_512: Path
    stage2: Path
    anchors: Path
    cogvideox: Path
    stage1: Path | None = None


@dataclass
class Source:
    """One container's tensors (prefix stripped) and which of them were consumed."""

    label: str
    path: Path
    tensors: dict[str, torch.Tensor]
    used: set[str] = field(default_factory=set)

    def take(self, key: str) -> torch.Tensor:
        if key not in self.tensors:
            raise ConversionError(f"{self.path}: missing tensor {key!r} ({self.label})")
        self.used.add(key)
        return self.tensors[key]


def load_container(path: Path, label: str, entry: str, prefix: str, trust_pickle: bool) -> Source:
    """The state dict ``container[entry]`` of a torch-saved file, with ``prefix`` stripped from every key."""
    if not path.is_file():
        raise ConversionError(f"{path}: no such file ({label})")
    try:
        container = torch.load(path, map_location="cpu", mmap=True, weights_only=not trust_pickle)
    except pickle.UnpicklingError as error:
        raise ConversionError(
            f"{path}: torch.load(weights_only=True) refused it ({str(error).splitlines()[0]}); if the file "
            "comes from a source you trust, convert with --trust-pickle (weights_only=False runs its pickle)"
        ) from error
    except RuntimeError as error:  # mmap needs the zip format; older files load without it
        if "mmap" not in str(error):
            raise ConversionError(f"{path}: cannot be read by torch.load ({error})") from error
        container = torch.load(path, map_location="cpu", weights_only=not trust_pickle)
    if not isinstance(container, Mapping) or entry not in container:
        keys = sorted(container) if isinstance(container, Mapping) else type(container).__name__
        raise ConversionError(f"{path}: expected a dict with {entry!r} ({label}), found {keys}")
    tensors: dict[str, torch.Tensor] = {}
    for key, value in container[entry].items():
        if not key.startswith(prefix):
            raise ConversionError(f"{path}: tensor {key!r} lacks the {prefix!r} prefix of a {label}")
        if not isinstance(value, torch.Tensor):
            raise ConversionError(f"{path}: entry {key!r} is a {type(value).__name__}, not a tensor")
        tensors[key[len(prefix) :]] = value
    return Source(label, path, tensors)


def _mlp(target: str, source: str, layout: Mapping[str, str]) -> dict[str, str]:
    """target.<index>.{weight,bias} <- source.<timm name>.{weight,bias} (+ BatchNorm statistics)."""
    names = ("weight", "bias", "running_mean", "running_var", "num_batches_tracked")
    return {f"{target}.{index}.{n}": f"{source}.{timm}.{n}" for timm, index in layout.items() for n in names}


def _decoder(target: str, source: str, layers: int) -> dict[str, Any]:
    """nn.TransformerDecoder layers -> layers.TransformerDecoder: in_proj split into q and kv."""
    mapping: dict[str, Any] = {}
    for i in range(layers):
        t, s = f"{target}.layers.{i}", f"{source}.layers.{i}"
        for ours, theirs in (("self_attention", "self_attn"), ("cross_attention", "multihead_attn")):
            for kind in ("weight", "bias"):
                mapping[f"{t}.{ours}.q.{kind}"] = (f"{s}.{theirs}.in_proj_{kind}", "q")
                mapping[f"{t}.{ours}.kv.{kind}"] = (f"{s}.{theirs}.in_proj_{kind}", "kv")
                mapping[f"{t}.{ours}.out.{kind}"] = f"{s}.{theirs}.out_proj.{kind}"
        for kind in ("weight", "bias"):
            mapping[f"{t}.ffn.0.{kind}"] = f"{s}.linear1.{kind}"
            mapping[f"{t}.ffn.3.{kind}"] = f"{s}.linear2.{kind}"
            for norm in ("norm1", "norm2", "norm3"):
                mapping[f"{t}.{norm}.{kind}"] = f"{s}.{norm}.{kind}"
    return mapping


def _encoder(target: str, source: str) -> dict[str, str]:
    return {
        **_mlp(f"{target}.anchor_encoder", f"{source}.traj_vocab_encoder", TIMM_MLP),
        **_mlp(f"{target}.offset_encoder", f"{source}.traj_offset_encoder", TIMM_MLP),
    }


def _dit(target: str, source: str, keys: list[str]) -> dict[str, str]:
    """Every ``source.*`` DiT tensor -> ``target.*``; their ``cond_proj`` is diffusers' ``text_proj``."""
    mapping = {}
    for key in keys:
        if key.startswith(source + ".") and ".ofs_embedding." not in key:
            rest = key[len(source) + 1 :].replace("patch_embed.cond_proj.", "patch_embed.text_proj.")
            mapping[f"{target}.{rest}"] = key
    return mapping


def build_mapping(config: WorldDriveConfig, sources: dict[str, Source]) -> dict[str, tuple[str, Any]]:
    """Our tensor name -> (source label, their name or (name, part)) for every non-VAE tensor."""
    planner_layout = TIMM_CONV_MLP_TIMM_ORDER if config.projector_dropout_timm else TIMM_CONV_MLP
    entries: dict[str, tuple[str, Any]] = {}

    def add(label: str, mapping: Mapping[str, Any]) -> None:
        for ours, theirs in mapping.items():
            entries[ours] = (label, theirs)

    add("stage2", _mlp("adapter.mlp", "adapters.adapters", TIMM_CONV_MLP))
    add("tadwm_1024", _encoder("trajectory_encoder", "traj_encoder"))
    add("tadwm_1024", _dit("world_model.transformer", "transformer", list(sources["tadwm_1024"].tensors)))
    planner = {
        "planner.ego_status_encoder.weight": "trajplanner.ego_status_encoder.weight",
        "planner.ego_status_encoder.bias": "trajplanner.ego_status_encoder.bias",
        "planner.wm_proj.weight": "trajplanner.wm_proj.weight",
        "planner.wm_proj.bias": "trajplanner.wm_proj.bias",
        "planner.traj_wm_proj.weight": "trajplanner.traj_wm_proj.weight",
        "planner.traj_wm_proj.bias": "trajplanner.traj_wm_proj.bias",
        **_mlp("planner.visual_projector", "trajplanner.visual_projector", planner_layout),
        **_mlp("planner.traj_projector", "trajplanner.traj_projector", TIMM_MLP),
        **_mlp("planner.trajectory_encoder.anchor_encoder", "trajencoder.traj_vocab_encoder", TIMM_MLP),
        **_mlp("planner.trajectory_encoder.offset_encoder", "trajplanner.traj_offset_encoder", TIMM_MLP),
        **_decoder("planner.decoder", "trajplanner.traj_visual_decoder", config.planner_decoder.layers),
    }
    for index in (0, 2):
        for kind in ("weight", "bias"):
            planner[f"planner.imitation_head.{index}.{kind}"] = f"trajplanner.cls_branch.{index}.{kind}"
            planner[f"planner.offset_head.{index}.{kind}"] = f"trajplanner.offset_branch.{index}.{kind}"
            planner[f"rewarder.reward_head.{index}.{kind}"] = (
                f"trajrefiner.refine_reward_heads.0.{index}.{kind}"
            )
            for head in range(5):
                planner[f"planner.sim_heads.{head}.{index}.{kind}"] = (
                    f"trajplanner.sim_reward_heads.{head}.{index}.{kind}"
                )
    rewarder = {
        "rewarder.future_queries.weight": "trajrefiner.future_scene_query.weight",
        "rewarder.latent_proj.weight": "trajrefiner.visual_proj.weight",
        "rewarder.latent_proj.bias": "trajrefiner.visual_proj.bias",
        **_decoder("rewarder.scene_decoder", "trajrefiner.refine_decoder", config.scene_decoder.layers),
        **_decoder(
            "rewarder.trajectory_decoder", "trajrefiner.traj_refine_decoder", config.trajectory_decoder.layers
        ),
    }
    add("stage2", planner)
    add("stage2", rewarder)
    add("stage2", _mlp("simulation.adapter.mlp", "adapters_wm.adapters", TIMM_CONV_MLP))
    add("stage2", _encoder("simulation.trajectory_encoder", "trajencoder_wm"))
    add(
        "tadwm_512",
        _dit("simulation.world_model.transformer", "transformer", list(sources["tadwm_512"].tensors)),
    )
    return entries


# Copies of a mapped tensor in other files: (label, their prefix) -> (label, the mapped copy's prefix).
DUPLICATES = (
    ("tadwm_1024", "adapters.adapters.", "stage2", "adapters.adapters."),
    ("tadwm_1024", "traj_encoder.", "stage2", "trajencoder."),
    ("stage2", "trajencoder.traj_offset_encoder.", "stage2", "trajplanner.traj_offset_encoder."),
    ("tadwm_512", "adapters.adapters.", "stage2", "adapters_wm.adapters."),
    ("tadwm_512", "traj_encoder.", "stage2", "trajencoder_wm."),
    ("stage2", "trajworldmodel.transformer.", "tadwm_512", "transformer."),
)


def _unused_reason(key: str) -> str | None:
    for pattern, reason in UNUSED:
        if re.search(pattern, key):
            return reason
    return None


def _split(tensor: torch.Tensor, part: str) -> torch.Tensor:
    """nn.MultiheadAttention's packed in_proj (3d, ...) -> its q rows (d) or its k and v rows (2d)."""
    dim = tensor.shape[0] // 3
    return tensor[:dim] if part == "q" else tensor[dim:]


def _same(a: torch.Tensor, b: torch.Tensor) -> bool:
    return a.shape == b.shape and bool(torch.equal(a.float(), b.float()))


def convert_authors(
    files: AuthorsFiles,
    out: str | Path,
    config: WorldDriveConfig | None = None,
    trust_pickle: bool = False,
    log: Callable[[str], None] = print,
) -> Path:
    """Convert the authors' files into the checkpoint directory ``out``; returns its path."""
    config = get_config("paper") if config is None else config
    if not config.simulation_world_model:
        raise ConversionError("the authors' release has two TA-DWMs: the config needs simulation_world_model")
    cogvideox = Path(files.cogvideox)
    scheduler = load_pretrained_scheduler_config(cogvideox)
    config = WorldDriveConfig.from_dict({**config.to_dict(), "scheduler": scheduler})
    anchors = np.load(files.anchors)
    if anchors.shape != (config.num_anchors, 8, 3):
        raise ConversionError(
            f"{files.anchors}: anchors of shape {anchors.shape}, expected ({config.num_anchors}, 8, 3)"
        )
    vocabulary = TrajectoryVocabulary(anchors, source=f"authors:{Path(files.anchors).name}")

    sources = {
        "tadwm_1024": load_container(
            Path(files.tadwm_1024), "TA-DWM .pkl", "model_state_dict", "module.", trust_pickle
        ),
        "tadwm_512": load_container(
            Path(files.tadwm_512), "TA-DWM .pkl", "model_state_dict", "module.", trust_pickle
        ),
        "stage2": load_container(Path(files.stage2), "Lightning .ckpt", "state_dict", "agent.", trust_pickle),
    }
    if files.stage1 is not None:
        sources["stage1"] = load_container(
            Path(files.stage1), "Lightning .ckpt", "state_dict", "agent.", trust_pickle
        )
    for key in ("trajencoder.traj_vocab", "trajencoder_wm.traj_vocab"):
        vocab = sources["stage2"].take(key)
        if not np.allclose(vocab.float().numpy(), anchors, atol=1e-6):
            raise ConversionError(f"{files.stage2}: {key!r} differs from the anchors in {files.anchors}")
    if "stage1" in sources:
        sources["stage1"].take("trajencoder.traj_vocab")

    with torch.device("meta"):
        model = WorldDrive(config, vocabulary)
    expected = model.state_dict()
    mapping = build_mapping(config, sources)
    state: dict[str, torch.Tensor] = {}
    dtypes: set[str] = set()
    for name, target in expected.items():
        if name.startswith("vae."):
            continue
        if name == "planner.anchors":
            state[name] = vocabulary.tensor()
            continue
        if name in ("rewarder.candidate_mean", "rewarder.candidate_std"):  # identity: not in their model
            state[name] = torch.zeros(target.shape) if name.endswith("mean") else torch.ones(target.shape)
            continue
        if name not in mapping:
            raise ConversionError(f"no tensor in the authors' files maps to {name!r}")
        label, theirs = mapping[name]
        key, part = theirs if isinstance(theirs, tuple) else (theirs, None)
        tensor = sources[label].take(key)
        if part is not None:
            tensor = _split(tensor, part)
        if tuple(tensor.shape) != tuple(target.shape):
            raise ConversionError(
                f"{sources[label].path}: tensor {key!r} has shape {list(tensor.shape)}, "
                f"{name!r} needs {list(target.shape)}"
            )
        dtypes.add(str(tensor.dtype))
        state[name] = tensor.float().contiguous() if tensor.is_floating_point() else tensor.clone()

    differences: list[str] = []
    for dup_label, dup_prefix, main_label, main_prefix in DUPLICATES:
        dup, main = sources[dup_label], sources[main_label]
        for key in [k for k in dup.tensors if k.startswith(dup_prefix) and _unused_reason(k) is None]:
            counterpart = main_prefix + key[len(dup_prefix) :]
            if counterpart not in main.tensors:
                raise ConversionError(
                    f"{dup.path}: tensor {key!r} has no counterpart {counterpart!r} in {main.path}"
                )
            dup.used.add(key)
            if not _same(dup.tensors[key], main.tensors[counterpart]):
                differences.append(f"{dup_label}:{key} != {main_label}:{counterpart} (kept {main_label})")
    if "stage1" in sources:
        stage1, stage2 = sources["stage1"], sources["stage2"]
        for key, tensor in stage1.tensors.items():
            if key not in stage2.tensors:
                raise ConversionError(
                    f"{stage1.path}: tensor {key!r} is not in the stage-2 checkpoint {stage2.path}"
                )
            stage1.used.add(key)
            if not _same(tensor, stage2.tensors[key]):
                differences.append(f"stage1:{key} != stage2:{key} (kept stage2)")

    ignored: dict[str, str] = {}
    for label, source in sources.items():
        for key in source.tensors:
            if key in source.used:
                continue
            reason = _unused_reason(key)
            if reason is None:
                raise ConversionError(
                    f"{source.path}: tensor {key!r} maps to nothing in the model ({source.label})"
                )
            ignored[f"{label}:{key}"] = reason

    vae = load_pretrained_vae(cogvideox)
    for key, tensor in vae.state_dict().items():
        state[f"vae.vae.{key}"] = tensor
    model.load_state_dict(state, strict=True, assign=True)
    model.compute_constant_buffers()
    model.eval()

    root = write_checkpoint(Path(out), config, model.state_dict(), vocabulary, name=Path(out).name)
    report = {
        "sources": {label: str(source.path) for label, source in sources.items()}
        | {"anchors": str(files.anchors), "cogvideox": str(cogvideox)},
        "source_dtypes": sorted(dtypes),
        "tensors_written": len(state),
        "differing_copies": differences,
        "unused_in_authors_forward": ignored,
    }
    (root / CONVERSION_FILE).write_text(json.dumps(report, indent=2))
    log(
        f"wrote {root} ({len(state)} tensors from {', '.join(sorted(sources))}; "
        f"VAE and scheduler from {cogvideox})"
    )
    for line in differences:
        log(f"  copies differ: {line}")
    log(f"  {len(ignored)} tensors unused by the authors' forward (listed in {root / CONVERSION_FILE})")
    return root

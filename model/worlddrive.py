"""WorldDrive assembled: ``plan`` (VAE -> adapter -> planner -> rewarder) and ``simulate`` (TA-DiT).

Sub-modules, for the training phases of the curriculum:
- ``vae`` (:class:`model.vae.CogVideoXVAE`): frozen; in the ``cpu`` preset trained from scratch first.
- ``adapter``, ``trajectory_encoder``, ``world_model``: trained together with
  :func:`model.world_model.world_model_loss` (history latents + trajectory tokens -> future latents).
- ``planner``: trained with :func:`model.planner.planner_loss` on top of frozen inherited parts
  (``planner.frozen_modules()``, copied from the world model by ``planner.inherit``).
- ``rewarder``: trained with :func:`model.rewarder.reward_loss` and
  :func:`model.rewarder.alignment_loss` against ``world_model_targets`` (frozen TA-DiT, one step).

One trajectory encoder per role: the world model conditions on its own ``trajectory_encoder``; the
planner's queries and the rewarder's candidate tokens e_k use the planner's frozen copy (equal to
the world model's at inheritance). With ``simulation_world_model`` (the ``paper`` preset) a second
TA-DiT, ``simulation`` (own adapter and trajectory encoder, at the world-model size), simulates and
makes the rewarder's targets, and ``rewarder_candidate_encoder`` may point e_k at its encoder.
The authors' ``navsim/agents/worlddrive/worlddrive_agent.py``
is inconsistent here: its rewarder embeds candidates with the planner's trajectory encoder
(``trajencoder``) in training but with the low-resolution world model's (``trajencoder_wm``) at
evaluation.
"""

from __future__ import annotations

import dataclasses
import operator
import time
from collections.abc import Callable, Iterable, Sequence
from contextlib import AbstractContextManager, nullcontext
from dataclasses import dataclass, field
from pathlib import Path
from typing import Protocol

import cv2
import numpy as np
import torch
from diffusers.models.embeddings import CogVideoXPatchEmbed
from torch import nn

from model import cogvideox
from model.adapter import VisualAdapter
from model.checkpoint import matched_state, read_checkpoint, write_checkpoint
from model.layers import planner_positions_authors, query_positions_authors, sincos_2d
from model.plan_graphs import PlanGraphs
from model.planner import MultiModalPlanner, PlannerOutput, select_top_k
from model.presets import PATCH_SIZE, WorldDriveConfig, get_config
from model.rewarder import FutureAwareRewarder
from model.trajectory_encoder import TrajectoryEncoder
from model.types import EGO_STATUS_DIM, NUM_HISTORY_FRAMES, NUM_POSES, InvalidInputError
from model.vae import CogVideoXVAE, build_cogvideox_vae
from model.vocabulary import TrajectoryVocabulary
from model.world_model import (
    TrajectoryAwareDiT,
    add_trajectory_embedding,
    load_pretrained_scheduler_config,
)

MAX_TOP_K = 16


class SimulationWorldModel(nn.Module):
    """The second TA-DiT, at ``world_model_image_size``, with its own visual adapter and trajectory
    encoder (``simulation_world_model``): it generates /simulate's futures and the rewarder's L_align
    targets, while the first TA-DiT is the planner-size representation model the planner inherits from.

    The authors' two TA-DWMs: the 512x1024 one behind the planner and the 256x512 one that stage 2
    loads as ``trajworldmodel`` with ``adapters_wm`` and ``trajencoder_wm``
    (``navsim/agents/worlddrive/worlddrive_agent.py``, ``initialize``).
    """

    def __init__(self, config: WorldDriveConfig) -> None:
        super().__init__()
        self.adapter = VisualAdapter(config.adapter_hidden)
        self.trajectory_encoder = TrajectoryEncoder(config.trajectory_hidden, config.trajectory_dim)
        self.world_model = TrajectoryAwareDiT(config)


def default_precision(preset: str, device: torch.device) -> tuple[bool, bool]:
    """(VAE bf16, networks bf16) defaults. On CUDA everything runs in bf16. On CPU the ``cpu`` preset
    runs in fp32, so training and ``worlddrive eval`` give the same numbers on every CPU (bf16 results
    depend on the kernels a CPU picks); the other presets run in bf16 only where :func:`fast_bf16`
    holds (AMX or AVX512-BF16), since elsewhere bf16 is emulated and slower than fp32. The service
    may still plan in bf16 where :func:`fast_bf16` says it pays."""
    if device.type == "cuda":
        return True, True
    bf16 = preset != "cpu" and fast_bf16(device)
    return bf16, bf16


def fast_bf16(device: torch.device) -> bool:
    """Whether bf16 autocast speeds up planning on ``device``.

    True on CUDA, and on CPUs with native bf16 matrix instructions (AMX tiles or AVX512-BF16), where
    bf16 kernels beat fp32 ones. False on other CPUs: there bf16 is emulated, which is slower than
    fp32. (The measurements behind the rule are in the documentation.)"""
    if device.type == "cuda":
        return True
    if device.type != "cpu":
        return False
    probes = ("_is_amx_tile_supported", "_is_avx512_bf16_supported")
    return any(bool(getattr(torch.cpu, name, lambda: False)()) for name in probes)


@dataclass
class PlanOutput:
    """``WorldDrive.plan`` results, all on CPU. B rows, k candidates in planner-score order."""

    trajectories: torch.Tensor  # (B, k, 8, 3) float32: anchor + offset
    planner_scores: torch.Tensor  # (B, k) log-sum score S
    sub_scores: dict[str, torch.Tensor]  # imitation (softmax prob), nc, dac, ttc, comfort, ep (sigmoid)
    rewards: torch.Tensor  # (B, k) Future-aware Rewarder reward
    selected: torch.Tensor  # (B,) long: argmax of each row's rewards (of its first k, see plan)
    timing_ms: dict[str, float] = field(default_factory=dict)  # encoders, planner, rewarder, total

    @property
    def selected_trajectories(self) -> torch.Tensor:
        """(B, 8, 3): each row's chosen plan."""
        rows = torch.arange(self.selected.shape[0])
        return self.trajectories[rows, self.selected]


class PlanStages(Protocol):
    """What can run :meth:`WorldDrive.plan`'s three networks in place of eager PyTorch (the plan
    runtimes of :mod:`model.export.runtimes`); the top-k selection stays in :meth:`WorldDrive.plan`."""

    def covers(self, batch: int) -> bool: ...

    def encode(self, frames: torch.Tensor) -> torch.Tensor: ...

    def plan(self, adapted: torch.Tensor, ego_status: torch.Tensor) -> PlannerOutput: ...

    def reward(
        self, visual_tokens: torch.Tensor, anchors: torch.Tensor, offsets: torch.Tensor
    ) -> torch.Tensor: ...


class WorldDrive(nn.Module):
    """The whole model. Build with :meth:`from_preset` or :meth:`from_pretrained`."""

    def __init__(
        self,
        config: WorldDriveConfig,
        vocabulary: TrajectoryVocabulary | None = None,
        vae: CogVideoXVAE | None = None,
        world_model: TrajectoryAwareDiT | None = None,
    ) -> None:
        super().__init__()
        vocabulary = (
            vocabulary if vocabulary is not None else TrajectoryVocabulary.kinematic(config.num_anchors)
        )
        if len(vocabulary) != config.num_anchors:
            raise ValueError(
                f"vocabulary has {len(vocabulary)} anchors, the config expects {config.num_anchors}"
            )
        self.config = config
        self.vocabulary = vocabulary
        # 1. Vision encoder: frozen CogVideoX VAE and the visual adapter.
        self.vae = vae if vae is not None else CogVideoXVAE(build_cogvideox_vae(config))
        self.adapter = VisualAdapter(config.adapter_hidden)
        # 2. World model: trajectory encoder and TA-DiT.
        self.trajectory_encoder = TrajectoryEncoder(config.trajectory_hidden, config.trajectory_dim)
        self.world_model = world_model if world_model is not None else TrajectoryAwareDiT(config)
        # 3. Planner, initialised from the world model's encoders and projections.
        self.planner = MultiModalPlanner(config, vocabulary.tensor())
        self.planner.inherit(
            self.trajectory_encoder, self.world_model.patch_proj, self.world_model.condition_proj
        )
        # 4. Rewarder.
        self.rewarder = FutureAwareRewarder(config)
        # 5. The simulation world model (a second TA-DiT), where the config has one.
        self.simulation = SimulationWorldModel(config) if config.simulation_world_model else None
        self.vae.single_chunk_history = config.history_single_chunk
        self.vae_bf16 = False  # runtime precision knobs, see set_autocast
        self.network_bf16 = False
        self.plan_graphs: PlanGraphs | None = None  # TorchScript graphs of plan(), see trace_plan
        # Another runtime for plan()'s networks (model.export.runtimes.attach); first if it covers a batch.
        self.plan_runtime: PlanStages | None = None
        # Another runtime for simulate()'s VAE decode (model.export.decode), latents -> frames.
        self.decode_runtime: Callable[[torch.Tensor], torch.Tensor] | None = None
        self.release: dict[str, object] = {}  # name, version, commit of a loaded checkpoint
        self.vae.requires_grad_(False)
        self.eval()

    # ----------------------------------------------------------------------------- construction
    @classmethod
    def from_preset(
        cls,
        preset: str,
        seed: int = 0,
        cogvideox_path: str | Path | None = None,
        vocabulary: TrajectoryVocabulary | None = None,
        device: str | torch.device = "cpu",
        vae_bf16: bool | None = None,
        network_bf16: bool | None = None,
    ) -> WorldDrive:
        """A freshly initialised model of a preset (seeded; the global RNG is left untouched).

        ``cogvideox_path``: a local CogVideoX-2B directory in diffusers layout (vae/, transformer/,
        scheduler/) whose weights replace the random VAE and DiT (``paper`` preset; any non-``cpu``
        preset whose shapes the directory's configs match); a missing directory raises
        FileNotFoundError; nothing is ever downloaded. The VAE and DiT are built on the meta device
        and loaded in place (:mod:`model.cogvideox`), so the peak memory is about one fp32 copy of
        the model. ``device="meta"`` builds shapes only. Precision defaults: see
        :func:`default_precision`.
        """
        config = get_config(preset)
        device = torch.device(device)
        with torch.random.fork_rng(devices=[]):
            torch.manual_seed(seed)
            if cogvideox_path is not None:
                if preset == "cpu":
                    raise ValueError(
                        "cogvideox_path holds CogVideoX-2B weights: only the 'paper' preset fits them"
                    )
                scheduler = load_pretrained_scheduler_config(cogvideox_path)
                config = WorldDriveConfig.from_dict({**config.to_dict(), "scheduler": scheduler})
                vae = CogVideoXVAE(cogvideox.load_vae(cogvideox_path, config))
                world_model = TrajectoryAwareDiT(config, cogvideox.load_transformer(cogvideox_path, config))
                model = cls(config, vocabulary, vae=vae, world_model=world_model)
                if model.simulation is not None:  # both TA-DiTs start from CogVideoX-2B
                    model.simulation.world_model.load_state_dict(world_model.state_dict())
            elif device.type == "meta":
                with torch.device("meta"):
                    model = cls(config, vocabulary)
            else:
                with device:  # initialise directly on the target device (fast for the paper preset on GPU)
                    model = cls(config, vocabulary)
        if device.type != "meta":
            model.to(device)
        default_vae, default_network = default_precision(preset, device)
        model.set_autocast(
            vae=default_vae if vae_bf16 is None else vae_bf16,
            networks=default_network if network_bf16 is None else network_bf16,
        )
        return model

    @classmethod
    def from_pretrained(
        cls, path: str | Path, preset: str | None = None, device: str | torch.device = "cpu"
    ) -> WorldDrive:
        """Load a checkpoint directory written by :meth:`save_pretrained` (files: :mod:`model.checkpoint`),
        strictly: a preset other than ``preset``, or a missing, extra or mis-shaped tensor, is a
        ``CheckpointError`` naming it."""
        files = read_checkpoint(path, expected_preset=preset)
        with torch.device("meta"):  # shapes only: the weights come from the file (no random init)
            model = cls(files.config, files.vocabulary)
        model.load_state_dict(matched_state(files, model.state_dict()), strict=True, assign=True)
        model.compute_constant_buffers()
        model.release = files.release
        model.planner.clear_query_cache()
        model.rewarder.clear_query_cache()
        model.vae.clear_padding_cache()
        model.to(device)
        model.set_autocast(*default_precision(files.config.preset, torch.device(device)))
        return model

    def compute_constant_buffers(self) -> None:
        """(Re)compute the non-persistent buffers (sin-cos positions) on the CPU: a model built on the
        meta device and loaded with ``assign=True`` has no values for them."""
        config = self.config
        h, w = config.planner_latent_size
        planner_positions = planner_positions_authors if config.authors_positions else sincos_2d
        query_positions = query_positions_authors if config.authors_positions else sincos_2d
        self.planner.visual_positions = planner_positions(
            config.planner_dim, h // PATCH_SIZE, w // PATCH_SIZE
        )
        self.rewarder.query_positions = query_positions(config.planner_dim, *config.world_model_latent_size)
        for module in self.modules():
            embedding = getattr(module, "pos_embedding", None)
            if isinstance(module, CogVideoXPatchEmbed) and embedding is not None and embedding.is_meta:
                module.pos_embedding = module._get_positional_embeddings(
                    module.sample_height,
                    module.sample_width,
                    module.sample_frames,
                    device=torch.device("cpu"),
                )
        left = [name for name, tensor in self.state_dict(keep_vars=True).items() if tensor.is_meta]
        left += [name for name, buffer in self.named_buffers() if buffer.is_meta]
        if left:
            raise RuntimeError(f"tensors without values after loading: {sorted(set(left))}")

    def save_pretrained(self, path: str | Path, *, version: str | None = None) -> None:
        """Write config.json (with a release record: name, ``version``, source commit, date),
        model.safetensors and vocabulary.json into ``path``."""
        write_checkpoint(path, self.config, self.state_dict(), self.vocabulary, version=version)

    def set_autocast(self, vae: bool, networks: bool | None = None) -> None:
        """bf16 autocast for the VAE, and for the networks (adapter, planner, rewarder, DiT).

        Runtime knobs, never saved. ``networks`` defaults to ``vae``.
        """
        self.vae_bf16 = bool(vae)
        self.network_bf16 = bool(vae if networks is None else networks)
        self.plan_graphs = None  # traced at the old precision
        self.plan_runtime = None  # checked at the old precision
        self.decode_runtime = None
        self.vae.autocast_bf16 = self.vae_bf16
        # Decoding in bf16 amplifies last-bit differences between batch sizes into visible pixel
        # differences, so on CPU (where simulate is not latency-bound) frames decode in fp32.
        self.vae.decode_bf16 = self.vae_bf16 and self.device.type == "cuda"

    def train(self, mode: bool = True) -> WorldDrive:
        if mode:
            self.plan_graphs = None  # weights are about to change
            self.plan_runtime = None
            self.decode_runtime = None
        return super().train(mode)

    def trace_plan(self, batch_sizes: Iterable[int]) -> None:
        """Run :meth:`plan`'s encoders and planner as TorchScript graphs for these batch sizes (traced
        now, at the current weights and precision; exactly the eager values). In a multi-threaded
        server they run without holding the GIL (see :mod:`model.plan_graphs`). ``set_autocast`` and
        ``train()`` drop them; other batch sizes run eagerly."""
        graphs = PlanGraphs(self, "encode_history", "run_planner")
        height, width = self.planner_image_size
        graphs.trace_batch_sizes(batch_sizes, (NUM_HISTORY_FRAMES, 3, height, width), EGO_STATUS_DIM)
        self.plan_graphs = graphs

    def run_planner(self, adapted: torch.Tensor, ego_status: torch.Tensor) -> PlannerOutput:
        """The planner over all anchors at the model's precision (the eager step of :meth:`plan`)."""
        with self._autocast():
            return self.planner(adapted, ego_status)

    def compile_plan(self, mode: str | None = None) -> None:
        """``torch.compile`` the plan path's heavy parts in place: the VAE encoder and the decoders.

        State dict keys are unchanged. Shapes are static, so each batch size compiles once (call
        :meth:`warmup`). On CUDA the default mode is ``reduce-overhead`` (CUDA graphs).
        """
        if mode is None and self.device.type == "cuda":
            mode = "reduce-overhead"
        decoders = (self.planner.decoder, self.rewarder.scene_decoder, self.rewarder.trajectory_decoder)
        for module in (self.vae.vae.encoder, *decoders):
            module.compile(dynamic=False, mode=mode)

    def set_vocabulary(self, vocabulary: TrajectoryVocabulary) -> None:
        """Swap in another vocabulary of the same size (e.g. fitted on benchmark expert trajectories)."""
        if len(vocabulary) != self.config.num_anchors:
            raise ValueError(
                f"vocabulary has {len(vocabulary)} anchors, the config expects {self.config.num_anchors}"
            )
        self.vocabulary = vocabulary
        self.planner.anchors.copy_(vocabulary.tensor().to(self.planner.anchors.device))
        self.planner.clear_query_cache()

    def enable_trajectory_adaln(self) -> None:
        """Add the TA-DiT's adaLN trajectory path (``dit_trajectory_adaln``) to this model, zero-initialised
        (the model computes the same function until trained), and record it in the config."""
        if self.config.dit_trajectory_adaln:
            return
        add_trajectory_embedding(self.world_model.transformer, self.config.trajectory_dim)
        if self.simulation is not None:
            add_trajectory_embedding(self.simulation.world_model.transformer, self.config.trajectory_dim)
        self.config = dataclasses.replace(self.config, dit_trajectory_adaln=True)

    # ----------------------------------------------------------------------------- properties
    @property
    def device(self) -> torch.device:
        return self.planner.anchors.device

    @property
    def anchors(self) -> torch.Tensor:
        """(N, 8, 3) vocabulary anchors on the model's device."""
        return self.planner.anchors

    @property
    def simulation_parts(self) -> tuple[VisualAdapter, TrajectoryEncoder, TrajectoryAwareDiT]:
        """The adapter, trajectory encoder and TA-DiT that simulate (and make the rewarder's targets):
        the simulation world model's where the config has one, else the one world model's."""
        if self.simulation is not None:
            return self.simulation.adapter, self.simulation.trajectory_encoder, self.simulation.world_model
        return self.adapter, self.trajectory_encoder, self.world_model

    @property
    def candidate_encoder(self) -> TrajectoryEncoder:
        """The trajectory encoder that embeds the rewarder's candidates (``rewarder_candidate_encoder``)."""
        if self.config.rewarder_candidate_encoder == "simulation" and self.simulation is not None:
            return self.simulation.trajectory_encoder
        return self.planner.trajectory_encoder

    @property
    def planner_image_size(self) -> tuple[int, int]:
        return self.config.planner_image_size

    @property
    def world_model_image_size(self) -> tuple[int, int]:
        return self.config.world_model_image_size

    @property
    def max_plan_batch(self) -> int:
        return self.config.max_plan_batch

    @property
    def default_simulation_steps(self) -> int:
        return self.config.default_simulation_steps

    def _autocast(self) -> AbstractContextManager:
        if not self.network_bf16:
            return nullcontext()
        return torch.autocast(self.device.type, dtype=torch.bfloat16)

    def _sync(self) -> None:
        if self.device.type == "cuda":
            torch.cuda.synchronize(self.device)

    # ----------------------------------------------------------------------------- inputs
    @staticmethod
    def prepare_frames(images: Sequence[np.ndarray], size: tuple[int, int]) -> torch.Tensor:
        """4 RGB uint8 (H, W, 3) arrays, oldest first -> (4, 3, H', W') float32 in [-1, 1] at ``size``.

        Resized with OpenCV (bilinear, as the authors' ``cv2.resize``); x / 255 * 2 - 1, as the authors'
        ``navsim/agents/worlddrive/worlddrive_features.py``.
        """
        if len(images) != NUM_HISTORY_FRAMES:
            raise InvalidInputError(
                "frames", f"expected {NUM_HISTORY_FRAMES} history frames, got {len(images)}"
            )
        height, width = size
        out = np.empty((NUM_HISTORY_FRAMES, height, width, 3), dtype=np.float32)
        for index, image in enumerate(images):
            array = np.asarray(image)
            if array.dtype != np.uint8 or array.ndim != 3 or array.shape[2] != 3:
                raise InvalidInputError(
                    f"frames[{index}]",
                    f"expected an RGB uint8 array (H, W, 3), got {array.dtype} {list(array.shape)}",
                )
            if array.shape[0] < 2 or array.shape[1] < 2:
                raise InvalidInputError(f"frames[{index}]", "image is smaller than 2x2 pixels")
            resized = cv2.resize(array, (width, height), interpolation=cv2.INTER_LINEAR)
            out[index] = resized.astype(np.float32) * (2.0 / 255.0) - 1.0
        # The (H, W, C) -> (C, H, W) copy in NumPy: a torch copy of this size would start an OpenMP
        # team on the caller's thread (a server's decode thread), competing with the model's.
        return torch.from_numpy(np.ascontiguousarray(out.transpose(0, 3, 1, 2)))

    def _check_frames(self, frames: torch.Tensor, size: tuple[int, int]) -> torch.Tensor:
        if not isinstance(frames, torch.Tensor):
            raise InvalidInputError("frames", "expected a torch tensor (B, 4, 3, H, W)")
        expected = (NUM_HISTORY_FRAMES, 3, *size)
        if frames.dim() != 5 or tuple(frames.shape[1:]) != expected:
            raise InvalidInputError(
                "frames", f"expected shape (B, {', '.join(map(str, expected))}), got {list(frames.shape)}"
            )
        if frames.shape[0] < 1:
            raise InvalidInputError("frames", "batch is empty")
        return frames.to(self.device, torch.float32)

    # ----------------------------------------------------------------------------- plan
    def encode_history(self, frames: torch.Tensor, adapter: VisualAdapter | None = None) -> torch.Tensor:
        """(B, 4, 3, H, W) -> adapted history latents (B, 2, 16, H/8, W/8); ``adapter`` defaults to the
        planner's."""
        latents = self.vae.encode_history(frames)
        with self._autocast():
            return (self.adapter if adapter is None else adapter)(latents).float()

    @torch.inference_mode()
    def plan(self, frames: torch.Tensor, ego_status: torch.Tensor, k: int | Sequence[int] = 5) -> PlanOutput:
        """frames (B, 4, 3, H, W) in [-1, 1] at ``planner_image_size``, ego_status (B, 8) -> PlanOutput.

        Stages (timed): encoders = VAE encode of the zero-padded history + adapter; planner = decoder
        over the 256 anchors + top-k by S; rewarder = candidate tokens e_k + rewarder over the k
        candidates. Rows are independent (eval mode).

        ``k``: one count for every row, or one per row (a batch of requests that ask different k).
        Every row then gets ``max(k)`` candidates in planner-score order, and row b's ``selected`` is
        the argmax of its own first ``k[b]`` rewards: the rewarder scores each candidate on its own,
        so row b's first ``k[b]`` candidates and its selection equal a run with ``k = k[b]``.
        """
        frames = self._check_frames(frames, self.planner_image_size)
        ego_status = torch.as_tensor(ego_status)
        if ego_status.dim() != 2 or ego_status.shape != (frames.shape[0], EGO_STATUS_DIM):
            raise InvalidInputError(
                "ego_status",
                f"expected shape ({frames.shape[0]}, {EGO_STATUS_DIM}), got {list(ego_status.shape)}",
            )
        if not torch.isfinite(ego_status).all():
            raise InvalidInputError("ego_status", "values must be finite")
        row_k = self._check_k(k, frames.shape[0])
        ego_status = ego_status.to(self.device, torch.float32)
        runtime, graphs, batch = self.plan_runtime, self.plan_graphs, frames.shape[0]
        if runtime is not None and runtime.covers(batch):
            encode, run_planner, reward = runtime.encode, runtime.plan, runtime.reward
        elif graphs is not None and graphs.covers(batch):
            encode, run_planner, reward = graphs.encode, graphs.plan, self.reward_tokens
        else:  # this batch size runs eagerly
            encode, run_planner, reward = self.encode_history, self.run_planner, self.reward_tokens
        start = time.perf_counter()
        adapted = encode(frames)
        self._sync()
        encoded = time.perf_counter()
        planner_out = run_planner(adapted, ego_status)
        top = select_top_k(planner_out, self.anchors, max(row_k))
        self._sync()
        planned = time.perf_counter()
        rewards = reward(planner_out.visual_tokens, top.anchors, top.offsets)
        beyond_k = torch.arange(rewards.shape[1], device=rewards.device) >= torch.tensor(
            row_k, device=rewards.device
        ).unsqueeze(1)
        selected = rewards.masked_fill(beyond_k, -torch.inf).argmax(dim=1)
        self._sync()
        done = time.perf_counter()
        timing = {
            "encoders": (encoded - start) * 1e3,
            "planner": (planned - encoded) * 1e3,
            "rewarder": (done - planned) * 1e3,
            "total": (done - start) * 1e3,
        }
        return PlanOutput(
            trajectories=top.trajectories.float().cpu(),
            planner_scores=top.scores.float().cpu(),
            sub_scores={key: value.float().cpu() for key, value in top.sub_scores.items()},
            rewards=rewards.float().cpu(),
            selected=selected.cpu(),
            timing_ms=timing,
        )

    def _check_k(self, k: int | Sequence[int], batch: int) -> list[int]:
        """``k`` as one count per row, each within 1..MAX_TOP_K (and the vocabulary's size)."""
        counts = list(k) if isinstance(k, Sequence) else [k] * batch
        if len(counts) != batch:
            raise InvalidInputError("k", f"expected one k or {batch} (one per row), got {len(counts)}")
        reason = f"must be an integer within 1..{MAX_TOP_K}, got {k!r}"
        try:
            checked = [operator.index(count) for count in counts]
        except TypeError:
            raise InvalidInputError("k", reason) from None
        if not all(1 <= count <= min(MAX_TOP_K, self.config.num_anchors) for count in checked):
            raise InvalidInputError("k", reason)
        return checked

    def reward_candidates(
        self, planner_out: PlannerOutput, anchors: torch.Tensor, offsets: torch.Tensor
    ) -> torch.Tensor:
        """Rewards (B, K) of candidates given by their anchors and offsets (B, K, 8, 3)."""
        return self.reward_tokens(planner_out.visual_tokens, anchors, offsets)

    def reward_tokens(
        self, visual_tokens: torch.Tensor, anchors: torch.Tensor, offsets: torch.Tensor
    ) -> torch.Tensor:
        """Rewards (B, K) from the planner's visual tokens (B, T, d) and candidates (B, K, 8, 3), eagerly."""
        with self._autocast():
            tokens = self.candidate_encoder.encode_candidates(anchors, offsets)
            return self.rewarder(visual_tokens, tokens).rewards

    # ----------------------------------------------------------------------------- simulate
    def trajectory_tokens(self, trajectories: torch.Tensor) -> torch.Tensor:
        """(B, 8, 3) trajectories -> (B, K, D) tokens for the simulating world model (K nearest anchors
        + offsets, through that model's trajectory encoder)."""
        encoder = self.simulation_parts[1]
        return encoder(trajectories.float(), self.anchors, self.config.topk, self.config.token_anchor_metric)

    @torch.inference_mode()
    def generate_latents(
        self,
        frames: torch.Tensor,
        trajectories: torch.Tensor,
        steps: int,
        seed: int | Sequence[int] = 0,
        on_step: Callable[[int, int], None] | None = None,
        sampler: str = "dpm",
    ) -> torch.Tensor:
        """History frames at world-model size and trajectories -> future latents (B, 3, 16, h, w).

        The DiT runs batched. The VAE runs batched in fp32 (rows then differ from single calls by float
        rounding only, at most one uint8 level after decoding) and row by row under bf16 autocast, whose
        kernels round differently at other batch sizes.
        """
        adapter, _, world_model = self.simulation_parts
        if self.vae.autocast_bf16:
            adapted = torch.cat([self.encode_history(row[None], adapter) for row in frames])
        else:
            adapted = self.encode_history(frames, adapter)
        with self._autocast():
            tokens = self.trajectory_tokens(trajectories)
            return world_model.generate(adapted, tokens, steps, seed=seed, sampler=sampler, on_step=on_step)

    @torch.inference_mode()
    def simulate(
        self,
        frames: torch.Tensor,
        trajectories: torch.Tensor,
        steps: int | None = None,
        seed: int | Sequence[int] = 0,
        on_step: Callable[[int, int], None] | None = None,
        sampler: str = "dpm",
    ) -> torch.Tensor:
        """Generate the 9 future frames (0.5 .. 4.5 s) a trajectory leads to.

        frames (B, 4, 3, Hw, Ww) in [-1, 1] at ``world_model_image_size``; trajectories (B, 8, 3) in the
        ego frame. ``seed``: one int for every row, or one per row. Returns uint8 (B, 9, Hw, Ww, 3).
        """
        frames = self._check_frames(frames, self.world_model_image_size)
        trajectories = torch.as_tensor(trajectories)
        if trajectories.shape != (frames.shape[0], NUM_POSES, 3):
            raise InvalidInputError(
                "trajectories",
                f"expected shape ({frames.shape[0]}, {NUM_POSES}, 3), got {list(trajectories.shape)}",
            )
        if not torch.isfinite(trajectories).all():
            raise InvalidInputError("trajectories", "values must be finite")
        steps = self.default_simulation_steps if steps is None else int(steps)
        if steps < 1:
            raise InvalidInputError("steps", "must be at least 1")
        if not isinstance(seed, int) and len(seed) != frames.shape[0]:
            raise InvalidInputError("seed", f"expected one int or {frames.shape[0]} ints, got {len(seed)}")
        latents = self.generate_latents(
            frames, trajectories.to(self.device, torch.float32), steps, seed, on_step, sampler
        )
        # (B, 9, 3, H, W) in [-1, 1]; row by row under bf16 (see generate_latents), else batched.
        if self.vae.decode_bf16:
            video = torch.cat([self.vae.decode(row[None]) for row in latents])
        elif self.decode_runtime is not None:
            video = self.decode_runtime(latents)
        else:
            video = self.vae.decode(latents)
        pixels = ((video + 1.0) * 127.5).round().clamp(0, 255).to(torch.uint8)
        return pixels.permute(0, 1, 3, 4, 2).contiguous().cpu()

    @torch.no_grad()
    def world_model_targets(
        self, low_frames: torch.Tensor, candidates: torch.Tensor, seed: int | Sequence[int] = 0
    ) -> torch.Tensor:
        """L_align targets: the frozen TA-DiT's 1-step future latents for each candidate, time-averaged.

        low_frames (B, 4, 3, Hw, Ww) at world-model size; candidates (B, K, 8, 3) -> (B, K, 16, h, w).
        All K candidates of a row share that row's noise (as ``forward_wm`` in the authors'
        ``navsim/agents/worlddrive/worlddrive_agent.py``). The VAE encode, then
        :meth:`world_model_targets_from_latents` (what training runs on cached latents).
        """
        latents = self.vae.encode_history(low_frames.to(self.device))
        return self.world_model_targets_from_latents(latents, candidates, seed)

    @torch.no_grad()
    def world_model_targets_from_latents(
        self, history_latents: torch.Tensor, candidates: torch.Tensor, seed: int | Sequence[int] = 0
    ) -> torch.Tensor:
        """:meth:`world_model_targets` from VAE history latents (B, 2, 16, h, w) at the world-model
        size: the simulating model's adapter, trajectory encoder and TA-DiT (``simulation_parts``: the
        simulation world model where the config has one), one denoising step per candidate."""
        batch, num_candidates = candidates.shape[:2]
        adapter, _, world_model = self.simulation_parts
        with self._autocast():
            adapted = adapter(history_latents.to(self.device)).float()
        adapted = adapted.repeat_interleave(num_candidates, dim=0)
        seeds = [int(seed)] * batch if isinstance(seed, int) else list(seed)
        row_seeds = [s for s in seeds for _ in range(num_candidates)]
        with self._autocast():
            tokens = self.trajectory_tokens(
                candidates.reshape(batch * num_candidates, NUM_POSES, 3).to(self.device)
            )
            future = world_model.generate(adapted, tokens, steps=1, seed=row_seeds)
        return future.mean(dim=1).reshape(batch, num_candidates, *future.shape[2:]).float()


__all__ = ["PlanOutput", "PlanStages", "SimulationWorldModel", "WorldDrive", "default_precision", "fast_bf16"]

"""Make the authors'-code parity fixtures (tests/fixtures/authors/): run the authors' WorldDrive modules.

Not run in CI: it needs the authors' public code (TabGuigui/WorldDrive, read at commit 11e4ba1) and
the diffusers version they pin, in a scratch environment outside the project.

How to run it
-------------
1. A scratch venv with the authors' packages (no torchvision: this script stubs it, because the
   torchvision wheel that pip resolves does not load with the CPU torch, and timm hard-imports it)::

       python3.11 -m venv /tmp/authors-venv
       /tmp/authors-venv/bin/pip install diffusers==0.34.0 timm==1.0.31 einops numpy safetensors
       /tmp/authors-venv/bin/pip install torch==2.13.0    # the CPU build, replacing what pip pulled in
       /tmp/authors-venv/bin/pip uninstall -y torchvision  # if pip pulled it in

2. The authors' repository checked out at DIR (``git archive`` of their commit can fail on a missing
   asset; exporting ``navsim/__init__.py``, ``navsim/agents/`` and ``ta_dwm/`` file by file with
   ``git show`` is enough).
3. From the project root::

       /tmp/authors-venv/bin/python tools/parity/make_authors_fixtures.py --authors DIR \\
           --out tests/fixtures/authors

What it does
------------
It builds the authors' modules at the ``paper-tiny`` widths (``model/presets.py``; imported from the
project, which needs only the standard library there) with fixed seeds, as their training would leave
them: the two TA-DWM world models (``ta_dwm/models/diffusion.py`` ``WorldModel``: trajectory encoder,
adapters, CogVideoX DiT), the stage-1 planner agent initialised from the planner-size TA-DWM
(``WorldDriveAgent.initialize(from_world_model=True)``), the stage-2 agent initialised from stage 1
and the world-model-size TA-DWM. "Training" is a seeded perturbation of every trained tensor (and of
the adapters' BatchNorm statistics, which drift in the authors' Lightning runs). Their checkpoints are
written in their container formats: ``tadwm_1024.pkl`` / ``tadwm_512.pkl``
(``{"model_state_dict": {"module.<key>": ...}}``, as their DeepSpeed loop saves) and
``stage1.ckpt`` / ``stage2.ckpt`` (Lightning: ``{"state_dict": {"agent.<key>": ...}, ...}``), plus
``anchors.npy`` and a tiny CogVideoX VAE and scheduler in diffusers layout (``cogvideox/``).

Then it runs their code: the VAE history encode of the zero-padded 8-frame clip (their feature
builder's call; the posterior mean is stored, their cache holds one sample of it), the stage-2 agent's
evaluation forward (planner scores and offsets, the top-5 candidates, the refiner's rewards and the
chosen plan), one TA-DiT denoising step of the simulation world model (``TrajWorldModel.step_eval``)
and one transformer forward of the planner-size world model with its RoPE. Inputs and outputs go to
``io.pt``; ``manifest.json`` lists the files, versions and the config.

Widths their code fixes and how they are reduced here: the planner's ``wm_feature_dim = 1920`` (a
class property that ignores their assignment), the DiT's ``time_embed_dim`` (not passed by their
builders: ``functools.partial``), the agent's hard-coded ``TrajEncoder``/``TrajWorldPlanner``/
``TrajWorldModelConfig``/``TrajWorldRefiner`` sizes (``functools.partial`` in the agent's module).
"""

from __future__ import annotations

import argparse
import functools
import importlib.abc
import importlib.machinery
import json
import sys
import types
from pathlib import Path
from typing import Any

ROOT = Path(__file__).resolve().parents[2]
STUBBED = (
    "torchvision",
    "transformers",
    "pytorch_lightning",
    "cv2",
    "omegaconf",
    "nuplan",
    "navsim.common",
    "navsim.evaluate",
    "navsim.planning",
    "navsim.agents.worlddrive.worlddrive_features",
)


class _StubMeta(type):
    def __getattr__(cls, name: str) -> str:
        if name.startswith("__"):
            raise AttributeError(name)
        return f"{cls.__name__}.{name}"


class _StubModule(types.ModuleType):
    def __getattr__(self, name: str) -> type:
        if name.startswith("__"):
            raise AttributeError(name)
        return _StubMeta(name, (), {"__init__": lambda self, *args, **kwargs: None})


class _StubFinder(importlib.abc.MetaPathFinder, importlib.abc.Loader):
    """Empty modules (any attribute is a placeholder class) for the packages the authors' modules import
    but these forwards never use."""

    def find_spec(self, fullname, path, target=None):
        if any(fullname == name or fullname.startswith(name + ".") for name in STUBBED):
            return importlib.machinery.ModuleSpec(fullname, self, is_package=True)
        return None

    def create_module(self, spec):
        module = _StubModule(spec.name)
        module.__path__ = []
        return module

    def exec_module(self, module):
        return None


def perturb(module, generator, scale: float = 0.05) -> None:
    """Seeded 'training': move every float parameter and BatchNorm statistic off its init value."""
    import torch

    with torch.no_grad():
        for name, tensor in list(module.named_parameters()) + list(module.named_buffers()):
            if not tensor.is_floating_point():
                continue
            noise = torch.randn(tensor.shape, generator=generator)
            if name.endswith("running_var"):
                tensor.copy_(0.5 + torch.rand(tensor.shape, generator=generator))
            elif name.endswith("running_mean"):
                tensor.add_(0.2 * noise)
            elif name.endswith("traj_vocab"):
                continue
            else:
                tensor.add_(scale * noise)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--authors", required=True, help="the authors' repository (navsim/, ta_dwm/)")
    parser.add_argument("--out", default=str(ROOT / "tests" / "fixtures" / "authors"))
    args = parser.parse_args()
    sys.meta_path.insert(0, _StubFinder())
    sys.path[:0] = [str(Path(args.authors).resolve()), str(ROOT)]

    import diffusers
    import numpy as np
    import torch
    from diffusers import AutoencoderKLCogVideoX, CogVideoXDPMScheduler
    from torch import nn

    from model.presets import COGVIDEOX_SCHEDULER, paper_tiny_config

    cfg = paper_tiny_config()
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    torch.manual_seed(0)
    gen = torch.Generator().manual_seed(1234)
    d, width = cfg.planner_dim, cfg.dit_width

    # --- the authors' modules, at paper-tiny widths --------------------------------------------
    import navsim.agents.worlddrive.worlddrive_agent as agent_mod
    import navsim.agents.worlddrive.worlddrive_generator as generator_mod
    import navsim.agents.worlddrive.worlddrive_planner as planner_mod
    import ta_dwm.models.diffusion as tadwm_mod
    import ta_dwm.models.traj_enc_navsim as tadwm_traj

    class Scheduler(CogVideoXDPMScheduler):
        @classmethod
        def from_pretrained(cls, *unused, **unused_kw):  # their hard-coded local path
            return cls(**COGVIDEOX_SCHEDULER)

    generator_mod.CogVideoXDPMScheduler = Scheduler
    for module, name in (
        (tadwm_mod, "CogVideoXTransformer3DModel_wTraj"),
        (generator_mod, "CogVideoXTransformer3DModel_wTraj"),
    ):
        setattr(module, name, functools.partial(getattr(module, name), time_embed_dim=cfg.dit_time_embed_dim))

    class TinyPlanner(planner_mod.TrajWorldPlanner):
        # Their __init__ assigns wm_feature_dim = 1920 (the 2B DiT's width); the property keeps ours.
        wm_feature_dim = property(lambda self: width, lambda self, value: None)

    vocab = np.load(ROOT / "model" / "assets" / "kinematic_anchors_256.npy")[:: 256 // cfg.num_anchors]
    vocab = np.ascontiguousarray(vocab[: cfg.num_anchors]).astype(np.float32)
    np.save(out / "anchors.npy", vocab)

    agent_mod.TrajEncoder = functools.partial(
        planner_mod.TrajEncoder,
        traj_vocab_size=cfg.num_anchors,
        traj_vocab_dim=d,
        traj_offset_dim=d,
        hidden_size=cfg.trajectory_hidden,
        topk=cfg.topk,
    )
    agent_mod.TrajWorldPlanner = functools.partial(
        TinyPlanner,
        traj_vocab_size=cfg.num_anchors,
        traj_vocab_dim=d,
        hidden_size=cfg.planner_decoder.ffn,
        decoder_head=cfg.planner_decoder.heads,
        decoder_dropout=cfg.planner_decoder.dropout,
        num_dec_layer=cfg.planner_decoder.layers,
    )
    world_h, world_w = cfg.world_model_image_size
    agent_mod.TrajWorldModelConfig = functools.partial(
        generator_mod.TrajWorldModelConfig,
        n_head_dit=cfg.dit_heads,
        dim_head_dit=cfg.dit_head_dim,
        n_layer_dit=cfg.dit_layers,
        traj_emb_final_dim=d,
        topk=cfg.topk,
    )
    # The agent builds TrajWorldModelConfig(image_size_width=256, image_size_height=512) (their names
    # for H and W); the world-model size is injected the same way.
    base_config = agent_mod.TrajWorldModelConfig
    agent_mod.TrajWorldModelConfig = lambda **kw: base_config(
        image_size_width=world_h, image_size_height=world_w
    )
    agent_mod.TrajWorldRefiner = functools.partial(
        agent_mod.TrajWorldRefiner,
        traj_vocab_dim=d,
        hidden_size=cfg.trajectory_hidden,
        h=world_h // 8,
        w=world_w // 8,
        visual_dim=d,
    )

    # --- TA-DWM world models (ta_dwm WorldModel), saved as their DeepSpeed .pkl ------------------
    real_tensor, real_cuda = torch.tensor, nn.Module.cuda

    def cpu_tensor(*a, **kw):
        kw.pop("device", None)
        return real_tensor(*a, **kw)

    def tadwm(image_size: tuple[int, int], seed: int) -> Any:
        torch.manual_seed(seed)
        targs = types.SimpleNamespace(
            vae_embed_dim=16,
            patch_size=1,
            image_size=image_size,
            traj_len=8,
            downsample_size=8,
            traj_vocab_size=cfg.num_anchors,
            traj_emb_dim=d,
            traj_dim=3,
            hidden_size=cfg.trajectory_hidden,
            topk=cfg.topk,
            n_head_dit=cfg.dit_heads,
            dim_head_dit=cfg.dit_head_dim,
            n_layer_dit=cfg.dit_layers,
            traj_emb_final_dim=d,
        )
        tadwm_traj.torch.tensor = cpu_tensor
        nn.Module.cuda = lambda self, *a, **kw: self  # type: ignore[method-assign]  # they call .cuda()
        try:
            model = tadwm_mod.WorldModel(
                targs, traj_vocab=vocab, with_visual_adapter=True, traj_encoder_type="navsim"
            )
        finally:
            tadwm_traj.torch.tensor = real_tensor
            nn.Module.cuda = real_cuda  # type: ignore[method-assign]
        perturb(model, gen)
        return model.eval()

    wm_1024 = tadwm(cfg.planner_image_size, 10)
    wm_512 = tadwm(cfg.world_model_image_size, 11)

    def save_pkl(model: nn.Module, name: str) -> None:
        state = {"module." + k: v.detach().clone() for k, v in model.state_dict().items()}
        torch.save({"model_state_dict": state}, out / name)

    save_pkl(wm_1024, "tadwm_1024.pkl")
    save_pkl(wm_512, "tadwm_512.pkl")

    def save_ckpt(agent: nn.Module, name: str, epoch: int) -> None:
        state = {"agent." + k: v.detach().clone() for k, v in agent.state_dict().items()}
        torch.save(
            {
                "epoch": epoch,
                "global_step": 100 * (epoch + 1),
                "pytorch-lightning_version": "2.5.0",
                "state_dict": state,
                "loops": {},
                "optimizer_states": [],
                "lr_schedulers": [],
            },
            out / name,
        )

    def agent(mode: str, checkpoint: str, worldmodel: str | None) -> Any:
        return agent_mod.WorldDriveAgent(
            trajectory_sampling=None,
            checkpoint_path=str(out / checkpoint),
            worldmodel_checkpoint_path=str(out / worldmodel) if worldmodel else None,
            training_mode=mode,
            vocab_path=str(out / "anchors.npy"),
            topk=cfg.topk,
        )

    # Stage 1: planner from the planner-size TA-DWM, then "trained" (frozen parts stay; the adapters'
    # BatchNorm statistics drift as under Lightning's train()).
    torch.manual_seed(20)
    stage1 = agent("traj", "tadwm_1024.pkl", None)
    stage1.initialize(from_world_model=True)
    frozen = {k for k, p in stage1.named_parameters() if not p.requires_grad}
    with torch.no_grad():
        for name, tensor in stage1.state_dict().items():
            if tensor.is_floating_point() and name not in frozen and "adapters" not in name:
                tensor.add_(0.05 * torch.randn(tensor.shape, generator=gen))
        for name, tensor in stage1.adapters.named_buffers():
            if name.endswith("running_mean"):
                tensor.add_(0.1 * torch.randn(tensor.shape, generator=gen))
    save_ckpt(stage1, "stage1.ckpt", 59)

    # Stage 2: from stage 1 and the world-model-size TA-DWM; the refiner "trained".
    torch.manual_seed(21)
    stage2 = agent("wm", "stage1.ckpt", "tadwm_512.pkl")
    stage2.initialize(from_world_model=True)
    perturb(stage2.trajrefiner, gen)
    save_ckpt(stage2, "stage2.ckpt", 9)

    # --- the tiny CogVideoX VAE and scheduler (diffusers layout) ---------------------------------
    torch.manual_seed(30)
    blocks = len(cfg.vae_block_out_channels)
    vae = AutoencoderKLCogVideoX(
        in_channels=3,
        out_channels=3,
        down_block_types=("CogVideoXDownBlock3D",) * blocks,
        up_block_types=("CogVideoXUpBlock3D",) * blocks,
        block_out_channels=cfg.vae_block_out_channels,
        latent_channels=16,
        layers_per_block=cfg.vae_layers_per_block,
        norm_num_groups=cfg.vae_norm_num_groups,
        temporal_compression_ratio=4,
        scaling_factor=cfg.vae_scaling_factor,
    ).eval()
    perturb(vae, gen, scale=0.02)
    vae.save_pretrained(out / "cogvideox" / "vae")
    Scheduler(**COGVIDEOX_SCHEDULER).save_pretrained(out / "cogvideox" / "scheduler")

    # --- run their code --------------------------------------------------------------------------
    io: dict[str, torch.Tensor] = {}
    with torch.no_grad():
        # History encode: [4 zero frames; 4 frames] as one clip through vae.encode (their feature builder).
        for key, size in (("planner", cfg.planner_image_size), ("world", cfg.world_model_image_size)):
            images = torch.randint(0, 256, (1, 4, 3, *size), generator=gen, dtype=torch.uint8)
            frames = (images.float() / 255.0 - 0.5) * 2  # their normalize_imgs
            clip = torch.cat([torch.zeros_like(frames), frames], dim=1).permute(0, 2, 1, 3, 4)
            latents = vae.encode(clip).latent_dist.mean * vae.config.scaling_factor
            io[f"images_{key}"] = images
            io[f"history_latents_{key}"] = latents.permute(0, 2, 1, 3, 4).contiguous()
        io["ego_status"] = torch.tensor([[0.0, 1.0, 0.0, 0.0, 6.5, 0.2, 0.4, -0.1]])

        evaluator = agent("wm", "stage2.ckpt", "tadwm_512.pkl")
        evaluator.initialize()
        evaluator.eval()
        captured: dict[str, tuple] = {}
        evaluator.trajplanner.register_forward_hook(lambda m, a, o: captured.__setitem__("planner", o))
        evaluator.trajrefiner.register_forward_hook(lambda m, a, o: captured.__setitem__("refiner", o))
        features = {
            "visual_token": io["history_latents_planner"][0],
            "low_visual_token": io["history_latents_world"][0],
            "status_feature": io["ego_status"][0],
        }
        plans = evaluator(features, targets=None, eval=True)
        _, final_rewards, offsets, (visual_token, _) = captured["planner"]
        _, _, _, refine_weight = captured["refiner"]
        io["planner_scores"] = final_rewards
        io["planner_offsets"] = offsets.reshape(1, cfg.num_anchors, 8, 3)
        io["planner_visual_tokens"] = visual_token
        io["topk_trajectories"] = torch.stack([plans[f"pred_traj_{i}"][0] for i in range(3)])[None]
        io["rewards"] = refine_weight.squeeze(-1)
        io["plan"] = plans["pred_traj_3"]

        # One denoising step of the simulation TA-DiT (stage 2's trajworldmodel, 1 step as its targets).
        adapted = evaluator.adapters_wm(io["history_latents_world"])
        trajectory = io["plan"].float()
        tokens = evaluator.trajencoder(trajectory, traj_train=False)
        latent_h, latent_w = world_h // 8, world_w // 8
        noise = torch.randn((1, 5, 16, latent_h, latent_w), generator=gen)
        step = evaluator.trajworldmodel.step_eval(adapted, noise.clone(), tokens, no_grad=True, timesteps=1)
        io["dit_adapted_history"], io["dit_tokens"], io["dit_noise"], io["dit_step"] = (
            adapted,
            tokens,
            noise,
            step,
        )

        # One transformer forward of the planner-size TA-DWM, with its RoPE (ta_dwm/models/diffusion.py).
        from ta_dwm.models.cogvideox_utils.embeddings import prepare_rotary_positional_embeddings

        ph, pw = cfg.planner_image_size
        rope = prepare_rotary_positional_embeddings(
            height=ph,
            width=pw,
            num_frames=5,
            vae_scale_factor_spatial=8,
            patch_size=2,
            attention_head_dim=cfg.dit_head_dim,
        )
        cond = wm_1024.adapters(io["history_latents_planner"])
        rep_tokens = torch.randn((1, cfg.topk, d), generator=gen)
        noisy = torch.randn((1, 5, 16, ph // 8, pw // 8), generator=gen)
        timestep = torch.tensor([501])
        velocity = wm_1024.transformer(
            hidden_states=noisy,
            encoder_hidden_states=cond,
            timestep=timestep,
            traj_embeds=rep_tokens,
            image_rotary_emb=rope,
        )
        io.update(
            rep_adapted_history=cond,
            rep_tokens=rep_tokens,
            rep_noisy=noisy,
            rep_timestep=timestep,
            rep_velocity=velocity,
        )

        # World-model tokens of trajectories whose nearest anchors differ between distances (heading
        # errors), through their agent-side encoder (summed-xy distance).
        base = torch.from_numpy(vocab[[1, 5, 9, 13]])
        wobble = torch.randn(base.shape, generator=gen) * torch.tensor([1.5, 0.8, 0.6])
        io["token_trajectories"] = base + wobble
        io["token_tokens"] = evaluator.trajencoder(io["token_trajectories"], traj_train=False)

    torch.save(
        {k: v.detach().float().contiguous() if v.is_floating_point() else v for k, v in io.items()},
        out / "io.pt",
    )
    files = sorted(
        str(p.relative_to(out)) for p in out.rglob("*") if p.is_file() and p.name != "manifest.json"
    )
    manifest = {
        "authors_repository": "TabGuigui/WorldDrive",
        "authors_commit": "11e4ba1",
        "versions": {"torch": torch.__version__, "diffusers": diffusers.__version__},
        "config": cfg.to_dict(),
        "files": {f: (out / f).stat().st_size for f in files},
        "stage2_state_keys": len(evaluator.state_dict()),
    }
    (out / "manifest.json").write_text(json.dumps(manifest, indent=2))
    print(json.dumps(manifest["files"], indent=2))


if __name__ == "__main__":
    main()

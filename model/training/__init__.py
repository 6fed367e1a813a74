"""Training: the WorldDrive curriculum (VAE -> TA-DWM -> planner -> rewarder).

One module per phase (``vae_phase``, ``world_model_phase``, ``planner_phase``, ``rewarder_phase``),
the phases as functions and the whole curriculum (``curriculum``), their default schedules
(``schedule``, torch-free), shared pieces (``frame_cache``: rendered frames and per-anchor PDM targets
on disk; ``latent_cache``: frozen-VAE latents; ``trainer``: the resumable loop; ``distributed``:
torchrun/DDP; ``common``: loading, freezing, saving) and the ``worlddrive train`` commands (``cli``).
Training builds on ``model.evaluation`` (the benchmark's anchors and PDM targets), never the reverse;
the evaluations of a trained checkpoint are ``model.evaluation``'s.
"""

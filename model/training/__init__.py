"""Training: the WorldDrive curriculum (VAE -> TA-DWM -> planner -> rewarder) and its evaluations.

One module per phase (``vae_phase``, ``world_model_phase``, ``planner_phase``, ``rewarder_phase``),
shared pieces (``frame_cache``: rendered frames and per-anchor PDM targets on disk; ``latent_cache``:
frozen-VAE latents; ``trainer``: the resumable loop; ``distributed``: torchrun/DDP), the evaluations
(``evaluate_plan``, ``evaluate_world_model``) and the ``worlddrive train|eval`` commands (``cli``).
"""

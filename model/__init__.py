"""WorldDrive model: world model (VAE, adapter, trajectory encoder, TA-DiT), planner and rewarder."""

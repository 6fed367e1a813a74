"""Simulation worker: runs batched TA-DiT denoising jobs from a queue (SQLite or Redis Streams)."""

"""WorldDrive HTTP service: POST /plan (synchronous, micro-batched) and POST /simulate (durable jobs)."""

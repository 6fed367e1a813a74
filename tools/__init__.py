"""Operator tools: benchmarks, load tests and test fixtures. Not needed to serve (the image omits them)."""

"""``worlddrive bench``: latency and throughput of the model, ``/plan`` and the simulation worker."""

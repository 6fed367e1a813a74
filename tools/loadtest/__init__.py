"""Open-loop load generation and latency measurement of a WorldDrive deployment.

One generator (``loadgen``) serves ``worlddrive loadtest`` (``cli``: a mixed ``/plan`` + ``/simulate``
workload against any base URL, tables and a plot from ``report``) and ``worlddrive bench plan``
(``tools.bench.plan``). Its parts: the arrival schedule (``arrivals``), the HTTP client (``client``),
the request bodies (``workload``) and a log-bucketed latency histogram (``histogram``). Every latency
is measured from the request's intended send time. ``locustfile`` offers the same workload to teams
that run Locust (a closed loop: see its docstring).
"""

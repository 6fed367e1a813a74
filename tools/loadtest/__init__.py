"""``worlddrive loadtest``: open-loop load and latency testing of a WorldDrive deployment, for users.

A mixed workload (a ``/plan`` rate plus a ``/simulate`` rate) is offered against any base URL with
constant or Poisson arrivals scheduled independently of the answers; every latency is measured from
the request's intended send time (no coordinated omission) into a log-bucketed histogram. See
``service/loadtest/cli.py`` for the command and ``service/loadtest/locustfile.py`` for Locust users.
"""

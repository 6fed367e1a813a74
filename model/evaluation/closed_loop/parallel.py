"""Episodes in parallel worker processes, deterministic by seed.

Each worker process builds its policies once (``PolicyFactory``: WorldDrive loads its checkpoint
with one torch thread) and runs the (spec, planner) jobs it is handed; results come back in job
order whatever the completion order, so a run is reproducible for any ``workers``. The specs,
their route-expert references included, are prepared in the workers too (``prepare_routes``).
"""

from __future__ import annotations

import multiprocessing
from collections.abc import Callable, Sequence
from concurrent.futures import Future, ProcessPoolExecutor, as_completed
from dataclasses import dataclass

import torch

from model.evaluation.closed_loop.episode import EpisodeResult, reference_spec, run_episode
from model.evaluation.closed_loop.planners import make_policy
from model.evaluation.closed_loop.routes import EpisodeSpec, make_route
from model.worlddrive import WorldDrive

_POLICIES: dict[str, object] = {}
_FACTORY: PolicyFactory | None = None


@dataclass(frozen=True)
class PolicyFactory:
    """Builds the named policies of ``model.evaluation.closed_loop.planners`` in a worker."""

    checkpoint: str | None = None
    torch_threads: int = 1

    def build(self, name: str):
        model = None
        if name.startswith("worlddrive"):
            model = _POLICIES.get("__model__")
            if model is None:
                torch.set_num_threads(self.torch_threads)
                if self.checkpoint is None:
                    raise ValueError(f"{name} needs a checkpoint")
                model = WorldDrive.from_pretrained(self.checkpoint)
                _POLICIES["__model__"] = model
        return make_policy(name, self.checkpoint, model=model)


def _init(factory: PolicyFactory) -> None:
    global _FACTORY
    _FACTORY = factory
    _POLICIES.clear()


def _policy(name: str):
    assert _FACTORY is not None
    if name not in _POLICIES:
        _POLICIES[name] = _FACTORY.build(name)
    return _POLICIES[name]


def _run(spec: EpisodeSpec, planner: str) -> EpisodeResult:
    return run_episode(spec, _policy(planner))


def _prepare(split: str, index: int, seed: int, duration_s: float, camera: tuple[int, int]) -> EpisodeSpec:
    return reference_spec(make_route(split, index, seed, duration_s).with_camera(*camera))


def _map(
    function: Callable, jobs: Sequence[tuple], workers: int, factory: PolicyFactory, progress: Callable | None
) -> list:
    if workers <= 1:
        _init(factory)
        out = []
        for job in jobs:
            out.append(function(*job))
            if progress:
                progress()
        return out
    results: list = [None] * len(jobs)
    context = multiprocessing.get_context("spawn")
    with ProcessPoolExecutor(workers, mp_context=context, initializer=_init, initargs=(factory,)) as pool:
        futures: dict[Future, int] = {pool.submit(function, *job): i for i, job in enumerate(jobs)}
        for future in as_completed(futures):
            results[futures[future]] = future.result()
            if progress:
                progress()
    return results


def prepare_routes(
    split: str,
    count: int,
    seed: int = 0,
    duration_s: float = 20.0,
    camera: tuple[int, int] = (64, 128),
    workers: int = 1,
    start: int = 0,
    progress: Callable | None = None,
) -> list[EpisodeSpec]:
    """``closed_loop_routes`` computed in ``workers`` processes."""
    jobs = [(split, i, seed, duration_s, camera) for i in range(start, start + count)]
    return _map(_prepare, jobs, workers, PolicyFactory(), progress)


def run_episodes(
    specs: Sequence[EpisodeSpec],
    planners: Sequence[str],
    factory: PolicyFactory,
    workers: int = 1,
    progress: Callable | None = None,
) -> dict[str, list[EpisodeResult]]:
    """Every spec driven by every planner; per planner, the results in spec order."""
    jobs = [(spec, planner) for planner in planners for spec in specs]
    flat = _map(_run, jobs, workers, factory, progress)
    return {planner: flat[i * len(specs) : (i + 1) * len(specs)] for i, planner in enumerate(planners)}

"""``--data procedural|navsim:ROOT|nuscenes:ROOT``: which samples a command trains or evaluates on.

``parse_data`` is the argparse type; ``open_split`` gives random access to one split of a source
(``len`` and ``[i]`` -> ``DrivingSample``), ``load_samples`` the first ``count`` samples with a progress
bar, and ``sample_at`` the same sample again in a worker process (each process opens a split once).

* ``procedural``: the benchmark's splits train / val / test / hard (``model.data.generate``);
* ``navsim:ROOT``: NAVSIM / OpenScene logs with nuPlan maps (``model.data.openscene``); splits
  ``navtrain``, ``navtest``, ``navmini`` (NAVSIM's scene filters) or a directory of ``navsim_logs``;
* ``nuscenes:ROOT``: nuScenes v1.0 tables (``model.data.nuscenes``), open-loop only (no PDM scorer).

``DataSpec.key`` names a source in cache directories: the procedural caches keep their names, a real
source adds its kind and a hash of its absolute root, so caches of different data never mix.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any, Protocol

import numpy as np

from model.data.data_spec import (
    DEFAULT_TEST_SPLIT,
    DEFAULT_TRAIN_SPLIT,
    KINDS,
    PROCEDURAL_SPLITS,
    DataSpec,
    add_data_argument,
    as_spec,
    parse_data,
)
from model.data.generate import ProceduralDataset, make_sample
from model.data.nuplan_map import MissingMapError
from model.data.nuscenes import NuScenesDataset
from model.data.openscene import OpenSceneDataset, history_decodes
from model.data.sample import DrivingSample
from model.evaluation.anchors import expert_trajectories as procedural_experts
from model.evaluation.anchors import fit_anchors, train_anchors

__all__ = [
    "DEFAULT_TEST_SPLIT",
    "DEFAULT_TRAIN_SPLIT",
    "KINDS",
    "PROCEDURAL_SPLITS",
    "DataSpec",
    "SampleSource",
    "add_data_argument",
    "as_spec",
    "data_anchors",
    "describe",
    "expert_trajectories",
    "load_samples",
    "open_split",
    "parse_data",
    "sample_at",
    "split_size",
]


class SampleSource(Protocol):
    """Random access to one split's samples."""

    def __len__(self) -> int: ...

    def __getitem__(self, index: int) -> DrivingSample: ...


def open_split(data: DataSpec | str | None, split: str, size: int | None = None) -> SampleSource:
    """Random access to ``split`` of ``data`` (procedural: the first ``size`` samples, default 10^6)."""
    spec = as_spec(data)
    spec.check_split(split)
    if spec.kind == "procedural":
        return ProceduralDataset(split, size or 1_000_000)
    if spec.kind == "navsim":
        return OpenSceneDataset(Path(spec.root or "."), split)
    return NuScenesDataset(Path(spec.root or "."), split)


_OPEN: dict[tuple[str, str], Any] = {}


def sample_at(data: DataSpec | str | None, split: str, index: int) -> DrivingSample:
    """``open_split(data, split)[index]``, the split opened once per process."""
    spec = as_spec(data)
    if spec.kind == "procedural":
        return make_sample(split, index)
    key = (str(spec), split)
    if key not in _OPEN:
        _OPEN[key] = open_split(spec, split)
    return _OPEN[key][index]


def split_size(data: DataSpec | str | None, split: str, wanted: int | None) -> int:
    """How many samples a command gets: ``wanted`` (procedural), at most the split's size otherwise."""
    spec = as_spec(data)
    if spec.kind == "procedural":
        if wanted is None:
            raise ValueError("the procedural benchmark needs a sample count")
        return wanted
    size = len(sample_source(spec, split))
    return size if wanted is None else min(wanted, size)


def sample_source(data: DataSpec | str | None, split: str) -> SampleSource:
    spec = as_spec(data)
    if spec.kind == "procedural":
        return open_split(spec, split)
    key = (str(spec), split)
    if key not in _OPEN:
        _OPEN[key] = open_split(spec, split)
    return _OPEN[key]


def load_samples(
    data: DataSpec | str | None, split: str, count: int | None, progress: bool = True
) -> list[DrivingSample]:
    """The first ``count`` samples of ``split`` (all of a real split when None), with a progress bar;
    a real sample that fails to load (a broken map crop) or whose history JPEGs do not decode is
    skipped and counted (stderr)."""
    from tqdm import tqdm

    spec = as_spec(data)
    size = split_size(spec, split, count)
    source = sample_source(spec, split)
    samples = []
    failed = undecodable = 0
    for index in tqdm(range(size), desc=f"load {split}", disable=not progress or spec.kind == "procedural"):
        if spec.kind == "procedural":
            samples.append(source[index])
            continue
        try:
            sample = source[index]
        except MissingMapError:
            raise
        except (ValueError, KeyError, IndexError) as error:
            failed += 1
            import logging

            logging.getLogger(__name__).warning("%s %s[%d] skipped: %s", spec, split, index, error)
            continue
        if not history_decodes(sample):
            undecodable += 1
            continue
        samples.append(sample)
    skipped = dict(getattr(source, "skipped", {}) or {})
    if failed:
        skipped["failed to load"] = failed
    if undecodable:
        skipped["undecodable history JPEG"] = undecodable
    if skipped and progress:
        import sys

        print(
            f"{spec} {split}: skipped " + ", ".join(f"{n} ({r})" for r, n in skipped.items()), file=sys.stderr
        )
    return samples


def describe(data: DataSpec | str | None, split: str) -> str:
    """A table title's source: "Procedural benchmark, test split" or "NAVSIM navtest (ROOT)"."""
    spec = as_spec(data)
    if spec.kind == "procedural":
        return f"Procedural benchmark, {split} split"
    return f"{'NAVSIM' if spec.kind == 'navsim' else 'nuScenes'} {split} ({spec.root})"


def expert_trajectories(data: DataSpec | str | None, split: str, count: int) -> np.ndarray:
    """(N, 8, 3) expert plans of the first ``count`` samples (at most the split's size)."""
    spec = as_spec(data)
    if spec.kind == "procedural":
        return procedural_experts(split, count)
    source = sample_source(spec, split)
    size = min(count, len(source))
    light = getattr(source, "expert_trajectory", None)
    return np.stack([light(i) if light else source[i].expert_trajectory for i in range(size)])


def data_anchors(
    data: DataSpec | str | None, split: str, num_samples: int, num_anchors: int, cache_dir: str | Path | None
) -> np.ndarray:
    """The anchor vocabulary: procedural, the benchmark's (``train_anchors``); a real source, the
    k-means of its own ``split`` experts (the paper's vocabulary is k-means over navtrain), cached."""
    spec = as_spec(data)
    if spec.kind == "procedural":
        return train_anchors(num_samples, num_anchors, cache_dir=cache_dir)
    path = None
    if cache_dir is not None:
        path = Path(cache_dir) / f"anchors_{spec.key}_{Path(split).stem}{num_samples}_k{num_anchors}.npy"
        if path.exists():
            return np.load(path)
    experts = expert_trajectories(spec, split, num_samples)
    if len(experts) < num_anchors:
        import sys

        print(
            f"{spec} {split}: {len(experts)} samples, fewer than the {num_anchors} anchors to fit: using "
            "the procedural benchmark's vocabulary",
            file=sys.stderr,
        )
        return train_anchors(num_samples, num_anchors, cache_dir=cache_dir)
    anchors = fit_anchors(experts, num_anchors)
    if path is not None:
        path.parent.mkdir(parents=True, exist_ok=True)
        np.save(path, anchors)
    return anchors

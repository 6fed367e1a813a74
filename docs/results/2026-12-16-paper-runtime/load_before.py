"""Peak memory of ``WorldDrive.from_preset("paper", cogvideox_path=DIR)`` with LAYERS DiT blocks, for
the loader before 2026-12-16 (run with the previous checkout first on PYTHONPATH):

    PYTHONPATH=<previous checkout> python load_before.py DIR LAYERS

DIR: a directory written by ``worlddrive bench load-memory --fake-layers LAYERS --keep DIR``. Prints
one JSON line: VmRSS before the load and at its peak, the peaks of RssAnon and RssFile (sampled every
5 ms), and (peak - before) over the fp32 size of the loaded model.
"""

import dataclasses
import json
import resource
import sys
import threading
import time

import torch

import model.worlddrive as wd
from model.presets import paper_config

PEAKS = {"RssAnon": 0.0, "RssFile": 0.0}


def rss_mb() -> float:
    with open("/proc/self/status") as handle:
        return next(int(line.split()[1]) for line in handle if line.startswith("VmRSS")) / 1024


def sample() -> None:
    while True:
        with open("/proc/self/status") as handle:
            for line in handle:
                key = line.split(":")[0]
                if key in PEAKS:
                    PEAKS[key] = max(PEAKS[key], int(line.split()[1]) / 1024)
        time.sleep(0.005)


def main() -> None:
    path, layers = sys.argv[1], int(sys.argv[2])
    wd.get_config = lambda preset: dataclasses.replace(paper_config(), dit_layers=layers)
    threading.Thread(target=sample, daemon=True).start()
    torch.set_num_threads(1)
    base = rss_mb()
    started = time.perf_counter()
    model = wd.WorldDrive.from_preset("paper", cogvideox_path=path)
    seconds = time.perf_counter() - started
    peak = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
    size = sum(p.numel() * p.element_size() for p in model.parameters()) / 2**20
    record = {
        "dit_layers": layers,
        "fp32_model_mb": round(size),
        "rss_before_mb": round(base),
        "peak_rss_mb": round(peak),
        "peak_minus_before_mb": round(peak - base),
        "ratio": round((peak - base) / size, 2),
        "load_s": round(seconds, 1),
        "peak_anon_mb": round(PEAKS["RssAnon"]),
        "peak_file_mb": round(PEAKS["RssFile"]),
        "anon_ratio": round((PEAKS["RssAnon"] - base) / size, 2),
    }
    print(json.dumps(record))


if __name__ == "__main__":
    main()

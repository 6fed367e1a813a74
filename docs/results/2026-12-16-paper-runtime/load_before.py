"""Peak RSS of WorldDrive.from_preset('paper', cogvideox_path=DIR) with the DiT at LAYERS blocks.
Usage: load.py DIR LAYERS  (run from the checkout whose code is measured)."""
import dataclasses, json, resource, sys, time
import torch
import model.worlddrive as wd
from model.presets import paper_config
path, layers = sys.argv[1], int(sys.argv[2])
wd.get_config = lambda preset: dataclasses.replace(paper_config(), dit_layers=layers)
def rss_mb():
    with open("/proc/self/status") as f:
        return next(int(l.split()[1]) for l in f if l.startswith("VmRSS")) / 1024
import threading
peaks = {"RssAnon": 0.0, "RssFile": 0.0}
def sample():
    while True:
        with open("/proc/self/status") as f:
            for l in f:
                key = l.split(":")[0]
                if key in peaks:
                    peaks[key] = max(peaks[key], int(l.split()[1]) / 1024)
        time.sleep(0.005)
threading.Thread(target=sample, daemon=True).start()
torch.set_num_threads(1)
base = rss_mb()
t = time.perf_counter()
m = wd.WorldDrive.from_preset("paper", cogvideox_path=path)
seconds = time.perf_counter() - t
peak = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
size = sum(p.numel() * p.element_size() for p in m.parameters()) / 2**20
print(json.dumps({"dit_layers": layers, "fp32_model_mb": round(size), "rss_before_mb": round(base),
    "peak_rss_mb": round(peak), "peak_minus_before_mb": round(peak - base), "ratio": round((peak - base) / size, 2),
    "load_s": round(seconds, 1), "peak_anon_mb": round(peaks["RssAnon"]), "peak_file_mb": round(peaks["RssFile"]),
    "anon_ratio": round((peaks["RssAnon"] - base) / size, 2)}))

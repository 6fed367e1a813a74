"""``worlddrive drive``: a fleet of simulated vehicles driving the procedural world over HTTP.

Each of ``--vehicles`` N vehicles is a process of its own (the simulator renders and steps in Python,
so threads would share one GIL) that drives ``--episodes`` closed-loop episodes on routes of its own
(``model.evaluation.closed_loop``), paced to the wall clock at ``--hz`` (``run_episode(...,
realtime_hz=hz)``): a reply later than the next tick is a missed tick. Vehicles start spread over one
tick period, as unsynchronised vehicles would.

The planner is the service, through :class:`HttpPolicy`:

* **streams** (the default): ``POST /streams`` per episode, then one frame per tick to
  ``POST /streams/{id}/plan`` with the tick's timestamp, ``DELETE`` at the end. At the first tick the
  vehicle first uploads its three earlier frames (its camera ran before it asked), each answered 409
  (warming up), so it gets a plan from the first tick; a 404 (the stream expired or was evicted)
  opens it again the same way;
* **stateless** (``--stateless``): ``POST /plan`` with the four frames every tick.

An answer that is not a plan (409, 429, 503, an error, a timeout) leaves the vehicle on its previous
plan, advanced by one tick (standing still before it has any). The report: the simulator's aggregate
metrics and driving score, the latency distribution the vehicles saw (per tick, as ``run_episode``
timed the policy call), missed ticks, answers by status, bytes uploaded per tick (request line,
headers and body), the server's own ``timing_ms`` (its overhead beside the model's forward), and the
client's CPU per tick (the vehicles' processes: simulator + HTTP client); a table and the JSON.
"""

from __future__ import annotations

import argparse
import collections
import contextlib
import http.client
import json
import math
import multiprocessing as mp
import os
import resource
import sys
import time
import uuid
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any
from urllib.parse import urlsplit

import numpy as np

from tools.loadtest.workload import encode_jpeg

TICK_S = 0.5
SERVER_TIMINGS = ("decode", "queue_wait", "model", "server_total")


@dataclass(frozen=True)
class DriveConfig:
    """One fleet run."""

    url: str
    vehicles: int = 1
    hz: float = 2.0
    episodes: int = 1
    duration_s: float = 20.0
    stateless: bool = False
    api_key: str | None = None
    split: str = "test"
    seed: int = 0
    k: int | None = None
    timeout_s: float = 5.0
    jpeg_quality: int = 90
    camera_size: tuple[int, int] = (64, 128)

    @property
    def mode(self) -> str:
        return "stateless" if self.stateless else "streams"


# ----------------------------------------------------------------------------- HTTP
class Connection:
    """One blocking HTTP/1.1 keep-alive connection (``http.client``), reopened after a failure;
    counts the bytes each request sends (request line, headers, body)."""

    def __init__(self, base_url: str, api_key: str | None, timeout_s: float) -> None:
        parts = urlsplit(base_url)
        self.host, self.port = parts.hostname or "127.0.0.1", parts.port or 80
        self.prefix = parts.path.rstrip("/")
        self.timeout_s = timeout_s
        self.headers = {"Authorization": f"Bearer {api_key}"} if api_key else {}
        self._conn: http.client.HTTPConnection | None = None

    def request(
        self, method: str, path: str, body: bytes = b"", content_type: str | None = None
    ) -> tuple[int, dict[str, str], bytes, int]:
        """(status, headers, body, bytes sent); status 0 when no answer came (timeout, connection)."""
        headers = dict(self.headers)
        if content_type:
            headers["Content-Type"] = content_type
        if body or method in ("POST", "PUT"):
            headers["Content-Length"] = str(len(body))
        target = self.prefix + path
        sent = len(f"{method} {target} HTTP/1.1\r\nHost: {self.host}:{self.port}\r\n") + len(body) + 2
        sent += sum(len(name) + len(value) + 4 for name, value in headers.items())
        sent += len("Accept-Encoding: identity\r\n")
        for attempt in (0, 1):
            try:
                if self._conn is None:
                    self._conn = http.client.HTTPConnection(self.host, self.port, timeout=self.timeout_s)
                self._conn.request(method, target, body=body, headers=headers)
                response = self._conn.getresponse()
                data = response.read()
                return response.status, {k.lower(): v for k, v in response.getheaders()}, data, sent
            except (OSError, http.client.HTTPException):
                self.close()
                if attempt == 1:
                    return 0, {}, b"", sent
        return 0, {}, b"", sent

    def close(self) -> None:
        if self._conn is not None:
            self._conn.close()
            self._conn = None


def multipart(files: list[tuple[str, bytes]], fields: dict[str, str]) -> tuple[bytes, str]:
    """A multipart/form-data body of JPEG ``files`` (name, bytes) and text ``fields``."""
    boundary = uuid.uuid4().hex
    chunks: list[bytes] = []
    for index, (name, data) in enumerate(files):
        chunks.append(
            f'--{boundary}\r\nContent-Disposition: form-data; name="{name}"; filename="f{index}.jpg"\r\n'
            "Content-Type: image/jpeg\r\n\r\n".encode()
        )
        chunks += [data, b"\r\n"]
    for name, value in fields.items():
        chunks.append(
            f'--{boundary}\r\nContent-Disposition: form-data; name="{name}"\r\n\r\n{value}\r\n'.encode()
        )
    chunks.append(f"--{boundary}--\r\n".encode())
    return b"".join(chunks), f"multipart/form-data; boundary={boundary}"


# ----------------------------------------------------------------------------- the policy
def advance(plan: np.ndarray | None, steps: int = 1) -> np.ndarray:
    """The previous plan seen from its first pose ``steps`` ticks on (the ego followed it), the last
    pose extended at the plan's final velocity; a standing plan without one."""
    if plan is None:
        return np.zeros((8, 3))
    poses = np.asarray(plan, dtype=np.float64)
    origin = poses[steps - 1]
    c, s = math.cos(origin[2]), math.sin(origin[2])
    rest = poses[steps:]
    step = poses[-1] - poses[-2]
    tail = np.stack([poses[-1] + step * (i + 1) for i in range(steps)])
    ahead = np.concatenate([rest, tail]) - origin
    x = c * ahead[:, 0] + s * ahead[:, 1]
    y = -s * ahead[:, 0] + c * ahead[:, 1]
    return np.stack([x, y, ahead[:, 2]], -1)


@dataclass
class PolicyStats:
    """What one vehicle's policy saw."""

    statuses: dict[str, int] = field(default_factory=dict)  # answers by status (0: none came)
    tick_upload_bytes: list[int] = field(default_factory=list)  # the tick's planning request only
    priming_upload_bytes: int = 0  # the streams' earlier frames at the first tick, and re-opens
    control_bytes: int = 0  # POST /streams and DELETE
    server_ms: dict[str, list[float]] = field(default_factory=lambda: {name: [] for name in SERVER_TIMINGS})
    request_latency_s: list[float] = field(default_factory=list)  # the planning request alone
    streams_opened: int = 0
    streams_deleted: int = 0
    reopened: int = 0
    fallbacks: int = 0  # ticks answered by the previous plan
    cpu_s: float = 0.0  # this process's CPU inside plan(): JPEG encoding, HTTP, JSON


class HttpPolicy:
    """A :class:`model.evaluation.closed_loop.DrivingPolicy` whose planner is the service."""

    needs_camera = True
    privileged = False

    def __init__(self, config: DriveConfig, vehicle: int) -> None:
        self.config = config
        self.vehicle = vehicle
        self.name = f"http-{config.mode}"
        self.http = Connection(config.url, config.api_key, config.timeout_s)
        self.stats = PolicyStats()
        self.stream_id: str | None = None
        self.primed = False
        self.previous: np.ndarray | None = None
        self.spec_size = config.camera_size

    # -- DrivingPolicy
    def reset(self, episode: Any) -> None:
        self._end_stream()
        self.previous = None
        self.spec_size = (int(episode.camera_height), int(episode.camera_width))
        if not self.config.stateless:
            self._open(f"veh{self.vehicle}-{episode.token}-{uuid.uuid4().hex[:6]}")

    def plan(self, observation: Any) -> np.ndarray:
        began = time.process_time()
        try:
            return self._plan(observation)
        finally:
            self.stats.cpu_s += time.process_time() - began

    def _plan(self, observation: Any) -> np.ndarray:
        ego = json.dumps(_ego_json(observation.ego_status))
        fields = (
            {"ego_status": ego} if self.config.k is None else {"ego_status": ego, "k": str(self.config.k)}
        )
        if self.config.stateless:
            files = [("frames", self._jpeg(frame)) for frame in observation.frames]
            status, body = self._post("/plan", files, fields)
        else:
            if not self.primed:
                self._prime(observation, fields)
            status, body = self._tick(observation.frame, observation.timestamp_s, fields)
            if status == 404:  # expired or evicted: open it again and go on from this tick
                self.stats.reopened += 1
                self._open(f"{self.stream_id}-r{self.stats.reopened}")
                self._prime(observation, fields)
                status, body = self._tick(observation.frame, observation.timestamp_s, fields)
        if status == 200:
            answer = json.loads(body)
            timing = answer.get("timing_ms", {})
            for name in SERVER_TIMINGS:
                if name in timing:
                    self.stats.server_ms[name].append(float(timing[name]))
            self.previous = np.asarray(answer["trajectory"]["poses"], dtype=np.float64)
            return self.previous
        self.stats.fallbacks += 1
        self.previous = advance(self.previous) if self.previous is not None else None
        return self.previous if self.previous is not None else advance(None)

    def close(self) -> None:
        self._end_stream()
        self.http.close()

    # -- requests
    def _jpeg(self, frame: np.ndarray) -> bytes:
        return encode_jpeg(frame, self.config.jpeg_quality)

    def _post(self, path: str, files: list[tuple[str, bytes]], fields: dict[str, str]) -> tuple[int, bytes]:
        body, content_type = multipart(files, fields)
        began = time.perf_counter()
        status, _, data, sent = self.http.request("POST", path, body, content_type)
        self.stats.request_latency_s.append(time.perf_counter() - began)
        self.stats.tick_upload_bytes.append(sent)
        self.stats.statuses[str(status)] = self.stats.statuses.get(str(status), 0) + 1
        return status, data

    def _tick(self, frame: np.ndarray, timestamp: float, fields: dict[str, str]) -> tuple[int, bytes]:
        tick_fields = {**fields, "timestamp": repr(float(timestamp))}
        return self._post(f"/streams/{self.stream_id}/plan", [("frame", self._jpeg(frame))], tick_fields)

    def _prime(self, observation: Any, fields: dict[str, str]) -> None:
        """Upload the three frames before this tick's (t - 1.5, -1.0, -0.5 s): each a 409."""
        for index in range(3):
            stamp = observation.timestamp_s - TICK_S * (3 - index)
            body, content_type = multipart(
                [("frame", self._jpeg(observation.frames[index]))], {**fields, "timestamp": repr(stamp)}
            )
            status, _, _, sent = self.http.request(
                "POST", f"/streams/{self.stream_id}/plan", body, content_type
            )
            self.stats.priming_upload_bytes += sent
            key = f"prime-{status}"
            self.stats.statuses[key] = self.stats.statuses.get(key, 0) + 1
        self.primed = True

    def _open(self, stream_id: str) -> None:
        height, width = self.spec_size
        body = json.dumps({"width": width, "height": height, "id": stream_id[:64]}).encode()
        status, _, data, sent = self.http.request("POST", "/streams", body, "application/json")
        self.stats.control_bytes += sent
        if status != 201:
            raise RuntimeError(f"POST /streams answered {status}: {data[:300]!r}")
        self.stream_id = json.loads(data)["id"]
        self.stats.streams_opened += 1
        self.primed = False

    def _end_stream(self) -> None:
        if self.stream_id is None:
            return
        status, _, _, sent = self.http.request("DELETE", f"/streams/{self.stream_id}")
        self.stats.control_bytes += sent
        if status == 204:
            self.stats.streams_deleted += 1
        self.stream_id = None


def _ego_json(status: Any) -> dict[str, Any]:
    return {
        "velocity": [round(float(v), 4) for v in status.velocity],
        "acceleration": [round(float(a), 4) for a in status.acceleration],
        "driving_command": status.driving_command,
    }


# ----------------------------------------------------------------------------- one vehicle
def drive_vehicle(config: DriveConfig, vehicle: int, barrier: Any, results: Any) -> None:
    """A vehicle process: build its routes, wait for the fleet, drive its episodes, report."""
    try:
        from model.evaluation.closed_loop import closed_loop_routes, run_episode

        specs = closed_loop_routes(
            config.split,
            config.episodes,
            seed=config.seed,
            duration_s=config.duration_s,
            start=vehicle * config.episodes,
            camera_size=config.camera_size,
        )
        policy = HttpPolicy(config, vehicle)
        barrier.wait()
        time.sleep(vehicle / (config.vehicles * config.hz))  # spread over one tick period
        cpu_before, wall_before = _cpu_s(), time.perf_counter()
        episodes = []
        for spec in specs:
            result = run_episode(spec, policy, realtime_hz=config.hz)
            episodes.append(result.to_json())
        policy.close()
        cpu = _cpu_s() - cpu_before
        results.put(
            {
                "vehicle": vehicle,
                "episodes": episodes,
                "policy": asdict(policy.stats),
                "cpu_s": cpu,
                "wall_s": time.perf_counter() - wall_before,
            }
        )
    except BaseException as error:  # the parent reports it; a vehicle never hangs the fleet
        results.put({"vehicle": vehicle, "error": f"{type(error).__name__}: {error}"})
        with_barrier_broken(barrier)


def with_barrier_broken(barrier: Any) -> None:
    with contextlib.suppress(Exception):
        barrier.abort()


def _cpu_s() -> float:
    usage = resource.getrusage(resource.RUSAGE_SELF)
    return usage.ru_utime + usage.ru_stime


# ----------------------------------------------------------------------------- the fleet
def run_fleet(config: DriveConfig, start_method: str | None = None) -> dict[str, Any]:
    """Drive the fleet (one process per vehicle) and return the report (see :func:`summarise`).
    ``start_method``: the processes' (default fork on Linux; spawn from a process with threads)."""
    context: Any = mp.get_context(start_method or ("fork" if sys.platform == "linux" else "spawn"))
    barrier = context.Barrier(config.vehicles + 1)
    results = context.Queue()
    processes = [
        context.Process(target=drive_vehicle, args=(config, v, barrier, results), daemon=True)
        for v in range(config.vehicles)
    ]
    for process in processes:
        process.start()
    with contextlib.suppress(Exception):  # a vehicle failed: its error is in the queue
        barrier.wait(timeout=600)
    began = time.perf_counter()
    budget = config.episodes * (config.duration_s + 30) + 120
    vehicles = [results.get(timeout=budget) for _ in processes]
    wall = time.perf_counter() - began
    for process in processes:
        process.join(timeout=30)
    errors = [v for v in vehicles if "error" in v]
    if errors:
        raise RuntimeError(f"{len(errors)} vehicle(s) failed: {errors[0]['error']}")
    return summarise(config, sorted(vehicles, key=lambda v: v["vehicle"]), wall)


def _percentiles_ms(samples_s: list[float]) -> dict[str, float | None]:
    if not samples_s:
        return {"p50": None, "p90": None, "p99": None, "max": None, "mean": None}
    values = np.asarray(samples_s) * 1000.0
    return {
        "p50": round(float(np.percentile(values, 50)), 2),
        "p90": round(float(np.percentile(values, 90)), 2),
        "p99": round(float(np.percentile(values, 99)), 2),
        "max": round(float(values.max()), 2),
        "mean": round(float(values.mean()), 2),
    }


def summarise(config: DriveConfig, vehicles: list[dict[str, Any]], wall_s: float) -> dict[str, Any]:
    """The fleet's report: driving metrics, latency, missed ticks, bytes, server timing, client CPU."""
    from model.evaluation.closed_loop import aggregate

    episodes = [episode for v in vehicles for episode in v["episodes"]]
    latencies = [lat for episode in episodes for lat in episode["latencies_s"]]
    ticks = sum(episode["ticks"] for episode in episodes)
    missed = sum(episode["missed_ticks"] for episode in episodes)
    stats = [v["policy"] for v in vehicles]
    statuses: collections.Counter[str] = collections.Counter()
    for s in stats:
        statuses.update(s["statuses"])
    tick_bytes = [b for s in stats for b in s["tick_upload_bytes"]]
    priming = sum(s["priming_upload_bytes"] for s in stats)
    server = {name: [t for s in stats for t in s["server_ms"][name]] for name in SERVER_TIMINGS}
    model_ms, total_ms = server["model"], server["server_total"]
    overhead = [total - model for total, model in zip(total_ms, model_ms, strict=True)]
    # The request's own handling: the overhead less the wait for a busy inference worker.
    handling = [over - wait for over, wait in zip(overhead, server["queue_wait"], strict=True)]
    cpu = sum(v["cpu_s"] for v in vehicles)
    return {
        "config": {**asdict(config), "api_key": "***" if config.api_key else None},
        "mode": config.mode,
        "vehicles": config.vehicles,
        "episodes": len(episodes),
        "wall_s": round(wall_s, 2),
        "driving": aggregate([episode["metrics"] for episode in episodes]),
        "ticks": ticks,
        "ticks_per_s": round(ticks / wall_s, 2) if wall_s > 0 else None,
        "missed_ticks": missed,
        "missed_tick_rate": round(missed / ticks, 4) if ticks else None,
        "latency_ms": _percentiles_ms(latencies),
        # A stream's first tick also uploads its three earlier frames: its latency is theirs too.
        "latency_ms_after_first_tick": _percentiles_ms([t for e in episodes for t in e["latencies_s"][1:]]),
        "request_latency_ms": _percentiles_ms([t for s in stats for t in s["request_latency_s"]]),
        "statuses": dict(sorted(statuses.items())),
        "fallback_ticks": sum(s["fallbacks"] for s in stats),
        "upload_bytes_per_tick": round(float(np.mean(tick_bytes)), 1) if tick_bytes else None,
        "upload_bytes_per_tick_with_priming": round((sum(tick_bytes) + priming) / len(tick_bytes), 1)
        if tick_bytes
        else None,
        "streams": {
            "opened": sum(s["streams_opened"] for s in stats),
            "deleted": sum(s["streams_deleted"] for s in stats),
            "reopened": sum(s["reopened"] for s in stats),
        },
        "server_timing_ms": {
            **{name: _mean(values) for name, values in server.items()},
            "overhead": _mean(overhead),
            "overhead_pct_of_model": round(100 * float(np.mean(overhead)) / float(np.mean(model_ms)), 1)
            if model_ms
            else None,
            "handling": _mean(handling),
            "handling_pct_of_model": round(100 * float(np.mean(handling)) / float(np.mean(model_ms)), 1)
            if model_ms
            else None,
            "answers_with_timing": len(model_ms),
        },
        "client_cpu_ms_per_tick": round(1000 * cpu / ticks, 2) if ticks else None,
        "client_http_cpu_ms_per_tick": round(1000 * sum(s["cpu_s"] for s in stats) / ticks, 2)
        if ticks
        else None,
        "client_cpu_cores": round(cpu / wall_s, 3) if wall_s > 0 else None,
        "per_vehicle": [
            {
                "vehicle": v["vehicle"],
                "driving_score": aggregate([e["metrics"] for e in v["episodes"]])["driving_score"],
                "ticks": sum(e["ticks"] for e in v["episodes"]),
                "missed_ticks": sum(e["missed_ticks"] for e in v["episodes"]),
                "p99_ms": _percentiles_ms([t for e in v["episodes"] for t in e["latencies_s"]])["p99"],
                "end_reasons": [e["end_reason"] for e in v["episodes"]],
            }
            for v in vehicles
        ],
    }


def _mean(values: list[float]) -> float | None:
    return round(float(np.mean(values)), 3) if values else None


def format_report(report: dict[str, Any]) -> str:
    """The report's Markdown tables."""
    latency, server, driving = report["latency_ms"], report["server_timing_ms"], report["driving"]
    quantiles = " / ".join(_fmt(latency[q]) for q in ("p50", "p90", "p99", "max"))
    split = " / ".join(_fmt(server[n]) for n in ("model", "server_total", "overhead"))
    overhead = f"{_fmt(server['overhead_pct_of_model'])} / {_fmt(server['handling_pct_of_model'])}"
    cpu = " / ".join(
        _fmt(report[name])
        for name in ("client_cpu_ms_per_tick", "client_http_cpu_ms_per_tick", "client_cpu_cores")
    )
    rows = [
        ("mode", report["mode"]),
        ("vehicles x episodes", f"{report['vehicles']} x {report['config']['episodes']}"),
        ("driving score (aggregate)", _fmt(driving.get("driving_score"))),
        ("route completion", _fmt(driving.get("route_completion"))),
        ("collisions per km", _fmt(driving.get("collisions_per_km"))),
        ("ticks / missed", f"{report['ticks']} / {report['missed_ticks']}"),
        ("latency p50 / p90 / p99 / max (ms)", quantiles),
        ("answers by status", ", ".join(f"{k}: {v}" for k, v in report["statuses"].items())),
        ("ticks on the previous plan", str(report["fallback_ticks"])),
        ("upload bytes per tick", _fmt(report["upload_bytes_per_tick"])),
        ("server model / total / overhead (ms)", split),
        ("server overhead, % of the model (all / without queue wait)", overhead),
        ("client CPU per tick, all / HTTP policy (ms) / cores", cpu),
        ("streams opened / deleted", f"{report['streams']['opened']} / {report['streams']['deleted']}"),
    ]
    lines = ["| | |", "|---|---|", *(f"| {name} | {value} |" for name, value in rows)]
    return "\n".join(lines)


def _fmt(value: object) -> str:
    if value is None:
        return "-"
    if isinstance(value, float):
        return f"{value:.3f}" if abs(value) < 10 else f"{value:.1f}"
    return str(value)


# ----------------------------------------------------------------------------- command line
def add_fleet_arguments(parser: argparse.ArgumentParser, duration_flag: bool = True) -> None:
    """The fleet's options (``worlddrive drive``, and ``worlddrive loadtest --vehicles``)."""
    parser.add_argument("--hz", type=float, default=2.0, help="planning ticks per second per vehicle")
    parser.add_argument("--episodes", type=int, default=1, help="episodes per vehicle, one after the other")
    parser.add_argument("--stateless", action="store_true", help="POST /plan with four frames, not streams")
    parser.add_argument("--split", default="test", help="procedural split of the routes")
    parser.add_argument("--route-seed", type=int, default=0, help="seed of the routes")
    parser.add_argument("--request-timeout", type=float, default=5.0, help="per request (s)")
    parser.add_argument("--camera", type=_camera, default=(64, 128), help="rendered camera size HxW")
    if duration_flag:
        parser.add_argument("--duration", type=float, default=20.0, help="seconds per episode")


def _camera(text: str) -> tuple[int, int]:
    try:
        height, width = (int(part) for part in text.lower().split("x"))
    except ValueError as error:
        raise argparse.ArgumentTypeError(f"expected HxW, e.g. 64x128, got {text!r}") from error
    return height, width


def register(cli: Any) -> None:
    """Add ``worlddrive drive``."""
    parser = cli.add_command(
        "drive",
        "a fleet of simulated vehicles driving closed-loop episodes against a running service",
        run_drive,
    )
    parser.add_argument("--url", default="http://127.0.0.1:8000", help="base URL of the service")
    parser.add_argument("--vehicles", type=int, default=1, help="vehicles driving at once")
    add_fleet_arguments(parser)
    parser.add_argument("--k", type=int, help="candidates per plan (default: the server's)")
    parser.add_argument("--api-key", help="sent as Authorization: Bearer <key>")
    parser.add_argument("--out", type=Path, help="write the JSON report here")


def config_from(args: argparse.Namespace, duration_s: float) -> DriveConfig:
    return DriveConfig(
        url=args.url,
        vehicles=args.vehicles,
        hz=args.hz,
        episodes=args.episodes,
        duration_s=duration_s,
        stateless=args.stateless,
        api_key=args.api_key,
        split=args.split,
        seed=args.route_seed,
        k=getattr(args, "k", None),
        timeout_s=args.request_timeout,
        camera_size=args.camera,
    )


def run_drive(args: argparse.Namespace) -> int:
    if args.vehicles < 1 or args.episodes < 1 or args.hz <= 0 or args.duration <= 0:
        print("--vehicles and --episodes must be >= 1, --hz and --duration > 0", file=sys.stderr)
        return 2
    return drive_and_report(config_from(args, args.duration), args.out)


def drive_and_report(config: DriveConfig, out: Path | None) -> int:
    """Wait for the service, drive the fleet, print the tables and JSON, write ``out``."""
    from tools.bench.machine import cpu_info, flags_line
    from tools.loadtest.client import wait_ready

    wait_ready(config.url)
    load_before = os.getloadavg()
    report = {"machine": cpu_info(), **run_fleet(config)}
    # Timings on a shared machine mean little without how busy it was (1, 5, 15 min averages).
    report["machine"]["load_average"] = {"before": load_before, "after": os.getloadavg()}
    print(flags_line(report["machine"]))
    print(format_report(report))
    text = json.dumps(report, indent=2)
    print(text)
    if out is not None:
        out.parent.mkdir(parents=True, exist_ok=True)
        out.write_text(text + "\n")
    return 0

"""The settings of both deployables, ``worlddrive serve`` and ``worlddrive worker``, read from
``WORLDDRIVE_*`` environment variables (and an optional ``.env``).

Every field is ``WORLDDRIVE_<FIELD NAME IN CAPITALS>``, e.g. ``WORLDDRIVE_MAX_BATCH_SIZE=1`` turns
batching off and ``WORLDDRIVE_API_KEYS=key-a,key-b`` turns API keys on. The worker reads the same
fields (queue, model, ``simulation_*``), so a worker started beside the service uses its queue and
model. The README's settings table is generated from this class (:mod:`worlddrive.settings_doc`).
This module imports no torch: ``worlddrive --help`` and the table generator stay fast.
"""

from __future__ import annotations

import re
from pathlib import Path
from typing import Annotated, Literal

from pydantic import Field, SecretStr, field_validator, model_validator
from pydantic_settings import BaseSettings, NoDecode, SettingsConfigDict

# The checkpoint `make run` serves when WORLDDRIVE_CHECKPOINT is unset (shipped by the training issue).
DEFAULT_CHECKPOINT = Path("checkpoints/worlddrive-cpu")
DEVICE_PATTERN = re.compile(r"cpu|cuda(:\d+)?")
EXPORTED_RUNTIMES = ("onnxruntime", "openvino")  # CPU-only here: built without a CUDA provider


def is_cuda(device: str) -> bool:
    """Whether a device setting names a CUDA device (``cuda`` or ``cuda:N``)."""
    return device.startswith("cuda")


class Settings(BaseSettings):
    """Effective configuration of one service or worker process."""

    model_config = SettingsConfigDict(
        env_prefix="WORLDDRIVE_", env_file=".env", env_file_encoding="utf-8", extra="ignore"
    )

    # --- model ---
    checkpoint: Path | None = Field(
        default=None,
        description="checkpoint directory; unset: the shipped checkpoints/worlddrive-cpu if it exists, "
        "else a random-init model of `preset` (logged as a warning)",
    )
    preset: str = Field(default="cpu", description="preset used when no checkpoint is found")
    device: str = Field(
        default="cpu",
        description="torch device of the model, for /plan and the simulation worker alike: cpu, cuda or "
        "cuda:N (`--device` on `worlddrive serve` and `worlddrive worker`); on CUDA /plan runs in bf16 "
        "(autocast_bf16=auto) on eager PyTorch (plan_runtime auto picks torch: the ONNX Runtime and "
        "OpenVINO exports run on CPU only). Naming CUDA where torch sees no CUDA device is a start-up "
        "error, never a silent fall-back to the CPU",
    )
    plan_compile: bool = Field(
        default=False,
        description="on CUDA, torch.compile the /plan VAE encoder and decoders (mode reduce-overhead, "
        "i.e. CUDA graphs) before the warm-up; off by default until measured to pay on the GPU in use "
        "(the warm-up then compiles every batch size, which takes minutes); CPU: not available",
    )
    seed: int = Field(default=0, description="seed of the random-init fallback model")
    torch_threads: int = Field(
        default=1,
        ge=1,
        description="torch intra-op threads of the serving process, shared by its /plan workers: give "
        "cores / plan_workers threads, so the workers do not oversubscribe the CPU",
    )
    autocast_bf16: bool | Literal["auto"] = Field(
        default="auto",
        description="bf16 autocast for /plan: true, false, or auto (on on CUDA and on CPUs with native bf16 "
        "matrix instructions, AMX tiles or AVX512-BF16, where it is faster than fp32; off on other CPUs, "
        "where bf16 is emulated and slower)",
    )
    plan_torchscript: bool = Field(
        default=True,
        description="on CPU, TorchScript graphs traced at start-up (one per batch size, same values as "
        "eager, run without holding the GIL) are one of the candidates of plan_runtime=auto; false takes "
        "them out (plan_runtime=torchscript with false is an error)",
    )
    plan_runtime: Literal["auto", "torch", "torchscript", "onnxruntime", "openvino"] = Field(
        default="auto",
        description="what runs /plan's encoders, planner and rewarder: auto (at start-up every installed "
        "runtime is built, checked against eager PyTorch and timed; the fastest that passes serves), or "
        "one of them; a runtime that is missing, fails to load or fails the check falls back to torch "
        "(logged, and shown in /info)",
    )
    export_dir: Path | None = Field(
        default=None,
        description="export cache of the ONNX Runtime / OpenVINO graphs (/plan and the worker's VAE "
        "decode), rebuilt when stale; unset: `<checkpoint>/export` if the checkpoint directory is "
        "writable, else `<data_dir>/export/<preset>-<weights digest>`",
    )
    plan_worker_nice: int = Field(
        default=0,
        ge=0,
        le=19,
        description="niceness added to the /plan inference threads, so the event loop (HTTP parsing, "
        "decoding, 503 answers) runs first on a saturated CPU; 0 by default, because a niced worker also "
        "yields to everything else on the machine and its batches, hence the tail latency, grow",
    )

    # --- /plan latency and batching ---
    latency_budget_ms: float = Field(
        default=53.0, gt=0, description="default per-request deadline, from arrival to the response"
    )
    response_margin_ms: float = Field(
        default=2.0, ge=0, description="part of the budget kept for encoding and sending the response"
    )
    max_batch_size: int | None = Field(
        default=None,
        ge=1,
        description="largest micro-batch; unset: the model's max_plan_batch; 1: no batching",
    )
    plan_workers: int = Field(
        default=2,
        ge=1,
        le=16,
        description="inference threads taking batches from the /plan queue; with N workers give each "
        "cores / N torch threads (WORLDDRIVE_TORCH_THREADS)",
    )
    max_batch_wait_ms: float = Field(
        default=2.0, ge=0, description="longest a partial batch waits, counted from its oldest request"
    )
    admission_quantile: float = Field(
        default=0.5,
        ge=0.0,
        le=1.0,
        description="quantile of recent batch times that admission control and shedding predict with: "
        "higher refuses earlier (fewer late answers, more 503s), lower admits more (fewer 503s, more "
        "answers past the deadline)",
    )
    loop_lag_shedding: bool = Field(
        default=True,
        description="take the event loop's recent worst lag (a 5 ms ticker) off each /plan deadline: on a "
        "saturated CPU a request's handler starts late, and admission should count that wait",
    )
    max_queue_size: int = Field(
        default=64, ge=1, description="queued /plan requests beyond which 503 at once"
    )
    retry_after_s: int = Field(default=1, ge=1, description="Retry-After sent with 503 answers")
    default_k: int = Field(
        default=5,
        ge=1,
        description="candidates returned when a request gives no k; at most the largest k a request may ask "
        "(the model's MAX_TOP_K, checked at start-up)",
    )
    warmup: bool = Field(default=True, description="run every batch size once before reporting ready")

    # --- requests ---
    max_body_bytes: int = Field(
        default=8 * 1024 * 1024, ge=1024, description="largest request body (413 above)"
    )
    max_image_pixels: int = Field(
        default=4096 * 4096, ge=1, description="largest decoded frame, width x height (decompression bombs)"
    )
    parallel_decode: bool = Field(
        default=True,
        description="decode half of a /plan request's four frames on a helper thread while the request's "
        "own thread decodes the rest (Pillow releases the GIL): less latency when a core is idle",
    )

    # --- per-vehicle streams (service/streams) ---
    stream_ttl_s: float = Field(
        default=30.0,
        gt=0,
        description="a stream unused this long expires (every tick or read refreshes it); its id then "
        "answers 404",
    )
    stream_max_streams: int = Field(
        default=1024,
        ge=1,
        description="live streams this process holds; a new one beyond it evicts the least recently used",
    )
    stream_max_bytes: int = Field(
        default=256 * 1024 * 1024,
        ge=1024,
        description="bytes of decoded frames all streams together hold; a tick beyond it evicts the least "
        "recently used streams",
    )
    stream_max_frames: int = Field(
        default=32,
        ge=4,
        description="frames one stream keeps (at the model's resolution); frames older than t - 1.5 s "
        "are dropped anyway, so this only bounds clients that tick faster than the history needs",
    )
    stream_max_stream_bytes: int | None = Field(
        default=None,
        ge=1024,
        description="bytes of decoded frames one stream keeps, the oldest going first; unset: only "
        "stream_max_frames bounds it. Leave room for five frames at the model's resolution (64x128x3 "
        "bytes each for the cpu preset, 512x1024x3 for the paper's), or ticks cannot plan",
    )
    stream_timestamp_tolerance_s: float = Field(
        default=0.1,
        gt=0,
        lt=0.25,
        description="how far a held frame's timestamp may be from the one the model wants (t - 1.5, "
        "-1.0, -0.5 s) and still be used for it",
    )

    # --- security and shutdown ---
    api_keys: Annotated[tuple[SecretStr, ...], NoDecode] = Field(
        default=(),
        description="comma-separated API keys, each `name:key` (the key of tenant `name`; several per name "
        "for rotation), `name:sha256:<hex>` (the key's SHA-256) or a bare key (its tenant named "
        "`key-<12 hex>`, a keyed hash); when keys are set every route but /healthz, /readyz and the page "
        "needs one, and each tenant sees only its own jobs",
    )
    api_keys_file: Path | None = Field(
        default=None,
        description="a file of more API keys, one entry per line in the same formats (`#` comments); "
        "re-read when it changes, so keys are added and revoked without a restart",
    )
    tenant_name_key: SecretStr | None = Field(
        default=None,
        description="key of the HMAC that names bare keys' tenants; unset: a fixed key, so a name can be "
        "checked against a guessed key. Set it once, the same on every replica: changing it renames "
        "bare keys' tenants (and orphans their jobs); named keys do not depend on it",
    )
    access_log: bool = Field(
        default=True,
        description="log one line per request (method, path, status, time, tenant; never the key)",
    )
    drain_timeout_s: float = Field(default=10.0, ge=0, description="how long shutdown waits for queued work")

    # --- per-tenant limits (service/quotas.py) ---
    tenant_plan_rate: float | None = Field(
        default=None,
        gt=0,
        description="/plan requests per second each tenant may make on this replica (token bucket); "
        "beyond it 429 with Retry-After; unset: no limit",
    )
    tenant_plan_burst: int = Field(
        default=10, ge=1, description="/plan requests a tenant may make at once above its rate (bucket size)"
    )
    tenant_simulate_rate: float | None = Field(
        default=None,
        gt=0,
        description="POST /simulate requests per second each tenant may make on this replica; "
        "unset: no limit",
    )
    tenant_simulate_burst: int = Field(
        default=5, ge=1, description="POST /simulate requests a tenant may make at once above its rate"
    )
    tenant_max_queued_jobs: int | None = Field(
        default=None,
        ge=1,
        description="queued simulation jobs one tenant may have; beyond it POST /simulate answers 429, so "
        "one tenant cannot fill the queue for everyone; unset: only simulation_max_queued applies",
    )

    # --- /simulate jobs (service/simulate, worker/) ---
    queue_url: str | None = Field(
        default=None,
        description="simulation job queue: redis://host:6379/0 (Redis Streams, scale-out) or "
        "sqlite:///path/jobs.db; unset: SQLite in data_dir (no server needed)",
    )
    data_dir: Path = Field(default=Path("data"), description="SQLite job database and videos")
    queue_key_prefix: str = Field(
        default="{worlddrive:sim}:",
        min_length=1,
        description="Redis key prefix of the job queue; a hash tag `{...}` puts every key of the queue in "
        "one Redis Cluster slot (a queue found under the same prefix without the braces is moved here)",
    )
    simulation_worker: Literal["process", "off"] = Field(
        default="process",
        description="process: `worlddrive serve` runs a `worlddrive worker` child process; "
        "off: only standalone workers run jobs",
    )
    simulation_worker_threads: int = Field(default=1, ge=1, description="torch threads of that worker")
    simulation_max_batch: int = Field(default=4, ge=1, le=64, description="jobs denoised as one batch")
    simulation_decode_runtime: Literal["auto", "torch", "onnxruntime", "openvino"] = Field(
        default="auto",
        description="what runs the worker's VAE decode: auto (exported decoders checked against PyTorch "
        "and timed at start-up; PyTorch unless one is faster), or one of them (used if it passes the "
        "check, else PyTorch)",
    )
    simulation_max_steps: int = Field(default=200, ge=1, description="largest `steps` a job may ask for")
    simulation_lease_s: float = Field(
        default=30.0, gt=0, description="a worker that misses heartbeats this long loses its jobs"
    )
    simulation_max_attempts: int = Field(default=3, ge=1, description="attempts before a job fails")
    simulation_retention_s: float = Field(
        default=24 * 3600.0, gt=0, description="videos are kept this long after their job finished"
    )
    simulation_drain_timeout_s: float = Field(
        default=20.0, ge=0, description="on SIGTERM a worker finishes its batch only if it can within this"
    )
    simulation_max_queued: int = Field(
        default=1000, ge=1, description="queued simulation jobs beyond which POST /simulate answers 503"
    )

    # --- completion webhooks (service/simulate/webhooks.py) ---
    webhook_hosts: Annotated[tuple[str, ...], NoDecode] = Field(
        default=(),
        description="comma-separated hosts (`host` or `host:port`) a POST /simulate `webhook` URL may name; "
        "none: webhooks are off (a request with one is a 422)",
    )
    webhook_secret: SecretStr | None = Field(
        default=None,
        description="secret each tenant's webhook signing key is derived from (GET /webhooks/secret); "
        "required with webhook_hosts, at least 16 characters, the same on every replica",
    )
    webhook_max_attempts: int = Field(
        default=8, ge=1, le=20, description="deliveries tried per webhook, 1 s apart then doubling"
    )
    webhook_timeout_s: float = Field(
        default=10.0, gt=0, le=60, description="how long one delivery waits for the receiver's answer"
    )

    @field_validator("device")
    @classmethod
    def _check_device(cls, value: str) -> str:
        value = value.strip().lower()
        if not DEVICE_PATTERN.fullmatch(value):
            raise ValueError(f"WORLDDRIVE_DEVICE must be cpu, cuda or cuda:N (N a GPU index), got {value!r}")
        return value

    @field_validator("api_keys", "webhook_hosts", mode="before")
    @classmethod
    def _split_keys(cls, value: object) -> object:
        if isinstance(value, str):
            return tuple(key.strip() for key in value.split(",") if key.strip())
        return value

    @model_validator(mode="after")
    def _check(self) -> Settings:
        if self.checkpoint is not None and not self.checkpoint.is_dir():
            raise ValueError(f"WORLDDRIVE_CHECKPOINT={self.checkpoint} is not a directory")
        if any(len(key.get_secret_value()) < 8 for key in self.api_keys):
            raise ValueError("WORLDDRIVE_API_KEYS: every key needs at least 8 characters")
        if self.webhook_hosts and (
            self.webhook_secret is None or len(self.webhook_secret.get_secret_value()) < 16
        ):
            raise ValueError(
                "WORLDDRIVE_WEBHOOK_HOSTS needs WORLDDRIVE_WEBHOOK_SECRET (16 characters or more)"
            )
        if self.response_margin_ms >= self.latency_budget_ms:
            raise ValueError("response_margin_ms must be smaller than latency_budget_ms")
        if self.plan_runtime == "torchscript" and not self.plan_torchscript:
            raise ValueError(
                "WORLDDRIVE_PLAN_RUNTIME=torchscript contradicts WORLDDRIVE_PLAN_TORCHSCRIPT=false"
            )
        if is_cuda(self.device):
            for name in ("plan_runtime", "simulation_decode_runtime"):
                if getattr(self, name) in EXPORTED_RUNTIMES:
                    raise ValueError(
                        f"WORLDDRIVE_{name.upper()}={getattr(self, name)} runs on the CPU only; with "
                        f"WORLDDRIVE_DEVICE={self.device} use auto or torch"
                    )
        elif self.plan_compile:
            raise ValueError("WORLDDRIVE_PLAN_COMPILE=true needs WORLDDRIVE_DEVICE=cuda (or cuda:N)")
        return self

    def resolved_checkpoint(self) -> Path | None:
        """The checkpoint directory to load, or None for a random-init model."""
        if self.checkpoint is not None:
            return self.checkpoint
        return DEFAULT_CHECKPOINT if DEFAULT_CHECKPOINT.is_dir() else None

    def public_view(self) -> dict[str, object]:
        """Non-secret effective settings (for /info and logs)."""
        secrets = {"api_keys", "api_keys_file", "tenant_name_key", "webhook_secret"}
        view = self.model_dump(mode="json", exclude=secrets)
        view["api_keys_enabled"] = bool(self.api_keys) or self.api_keys_file is not None
        return view

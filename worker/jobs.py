"""The simulation job: its states, the allowed transitions and the record both queue backends keep.

A job moves ``queued -> running -> succeeded | failed | canceled``; a running job whose lease
expires (its worker died) goes back through ``running -> running`` with a new lease, and a job
released on shutdown goes ``running -> queued``. ``expired`` is a succeeded job whose video was
deleted after the retention period; its record stays, so the video endpoint can answer 410.
Terminal states never change again, except ``succeeded -> expired``.

Every job has an **owner**: the tenant that created it (``service.tenants``: a configured key name,
or a keyed hash of a bare key; :data:`ANONYMOUS` when the service runs without keys, and for every
job written before owners existed). The API shows, lists, streams and cancels a job only for its
owner, and an ``Idempotency-Key`` is unique per owner, so one tenant can neither see nor replay
another's jobs. The owner is a name, never a key: the queue stores it in the clear.
"""

from __future__ import annotations

import enum
import io
import re
import secrets
from dataclasses import dataclass

import numpy as np

from model.types import NUM_HISTORY_FRAMES, NUM_POSES


class JobStatus(enum.StrEnum):
    QUEUED = "queued"
    RUNNING = "running"
    SUCCEEDED = "succeeded"
    FAILED = "failed"
    CANCELED = "canceled"
    EXPIRED = "expired"

    @property
    def terminal(self) -> bool:
        return self in TERMINAL_STATES


TERMINAL_STATES = frozenset({JobStatus.SUCCEEDED, JobStatus.FAILED, JobStatus.CANCELED, JobStatus.EXPIRED})

# Every transition a backend may make; anything else is a bug.
TRANSITIONS: dict[JobStatus, frozenset[JobStatus]] = {
    JobStatus.QUEUED: frozenset({JobStatus.RUNNING, JobStatus.CANCELED, JobStatus.FAILED}),
    JobStatus.RUNNING: frozenset(
        {JobStatus.RUNNING, JobStatus.QUEUED, JobStatus.SUCCEEDED, JobStatus.FAILED, JobStatus.CANCELED}
    ),
    JobStatus.SUCCEEDED: frozenset({JobStatus.EXPIRED}),
    JobStatus.FAILED: frozenset(),
    JobStatus.CANCELED: frozenset(),
    JobStatus.EXPIRED: frozenset(),
}


# The owner of jobs made without API keys, and of every job stored before jobs had owners.
ANONYMOUS = "anonymous"
# What an owner (a tenant name) may be: queue keys and metric labels are built from it, so no ':',
# braces or spaces, and short.
OWNER_PATTERN = re.compile(r"[A-Za-z0-9._-]{1,64}")


def check_owner(owner: str) -> str:
    """``owner`` if it is a valid owner name, else ValueError naming the rule."""
    if not OWNER_PATTERN.fullmatch(owner):
        raise ValueError(f"owner {owner!r} must be 1-64 letters, digits or '._-'")
    return owner


class WebhookStatus(enum.StrEnum):
    """Where a job's completion webhook stands (``None`` on a job without a webhook)."""

    PENDING = "pending"  # not delivered yet: due once the job is terminal, then retried with backoff
    DELIVERED = "delivered"  # the receiver answered 2xx
    FAILED = "failed"  # every attempt failed (or the host left the allow-list); no more tries


def can_transition(current: JobStatus, target: JobStatus) -> bool:
    """Whether the state machine allows ``current -> target``."""
    return target in TRANSITIONS[current]


class ErrorCode(enum.StrEnum):
    """Machine-readable reasons a job failed (``error.code`` in the API)."""

    ATTEMPTS_EXHAUSTED = "attempts_exhausted"  # its workers died or failed max_attempts times
    RUNNER_ERROR = "runner_error"  # the simulation raised on its last allowed attempt
    BAD_PAYLOAD = "bad_payload"  # the stored input could not be decoded
    CANCELED = "canceled"


def new_job_id() -> str:
    """An unguessable job id (128 bits from the OS's CSPRNG, URL-safe)."""
    return "sim_" + secrets.token_urlsafe(16)


def new_lease_token() -> str:
    """A fencing token: a completion is accepted only with the token of the current lease."""
    return secrets.token_hex(16)


@dataclass(frozen=True)
class JobSpec:
    """What a job asks for. Jobs with equal ``batch_key`` can be denoised as one batch."""

    preset: str
    height: int
    width: int
    steps: int
    seed: int
    fps: float

    @property
    def batch_key(self) -> tuple[str, int, int, int]:
        return (self.preset, self.height, self.width, self.steps)


@dataclass(frozen=True)
class SimulationInput:
    """The heavy part of a job: four RGB history frames at the world model's size and the trajectory."""

    frames: np.ndarray  # (4, H, W, 3) uint8, oldest first
    trajectory: np.ndarray  # (8, 3) float32: x, y, heading per pose

    def __post_init__(self) -> None:
        frames = self.frames
        if frames.dtype != np.uint8 or frames.ndim != 4 or frames.shape[0] != NUM_HISTORY_FRAMES:
            raise ValueError(f"frames must be uint8 (4, H, W, 3), got {frames.dtype} {frames.shape}")
        if self.frames.shape[3] != 3:
            raise ValueError(f"frames must be RGB, got {self.frames.shape[3]} channels")
        if self.trajectory.shape != (NUM_POSES, 3):
            raise ValueError(f"trajectory must be (8, 3), got {self.trajectory.shape}")

    def to_bytes(self) -> bytes:
        """Serialise as an uncompressed ``.npz`` (no pickle)."""
        buffer = io.BytesIO()
        np.savez(buffer, frames=self.frames, trajectory=self.trajectory.astype(np.float32))
        return buffer.getvalue()

    @classmethod
    def from_bytes(cls, data: bytes) -> SimulationInput:
        with np.load(io.BytesIO(data), allow_pickle=False) as archive:
            return cls(frames=archive["frames"], trajectory=archive["trajectory"])


@dataclass(frozen=True)
class JobError:
    code: str
    message: str


@dataclass
class Job:
    """The record of one job, as both backends return it (timestamps are Unix seconds)."""

    id: str
    spec: JobSpec
    status: JobStatus
    created_at: float
    progress_step: int = 0
    progress_total: int = 0
    attempts: int = 0
    started_at: float | None = None
    finished_at: float | None = None
    expires_at: float | None = None
    error: JobError | None = None
    cancel_requested: bool = False
    queue_position: int | None = None
    video_bytes: int | None = None
    reclaims: int = 0
    worker_id: str | None = None  # the worker holding (or last holding) the lease
    request_id: str | None = None  # the X-Request-ID of the POST /simulate that created the job
    owner: str = ANONYMOUS  # the tenant that created the job (see the module docstring)
    webhook_url: str | None = None  # called once the job is terminal
    webhook_status: WebhookStatus | None = None
    webhook_attempts: int = 0  # deliveries tried so far
    webhook_error: str | None = None  # why the last delivery failed


@dataclass(frozen=True)
class Lease:
    """A worker's claim on one job. Every write the worker makes presents ``token``."""

    job_id: str
    token: str
    spec: JobSpec
    attempt: int
    request_id: str | None = None  # the creating request's ID, for the worker's log lines
    owner: str = ANONYMOUS  # the job's tenant: the Redis backend names its per-tenant keys by it

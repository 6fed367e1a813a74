"""Tenants: who a request is, from its API key.

An API key says both "may use the service" and "whose data is this": every simulation job records
the tenant that created it, and the job routes answer only that tenant (``worker.jobs``). A tenant is
a **name**, never a key, so the name is what the queue stores, the access log prints and the
Prometheus labels carry.

Keys come from ``WORLDDRIVE_API_KEYS`` (comma-separated) and ``WORLDDRIVE_API_KEYS_FILE`` (one per
line; blank lines and ``#`` comments are skipped). Each entry is one of:

* ``name:key``: the key belongs to tenant ``name`` (1-64 letters, digits or ``._-``). A name may have
  several keys, which is how a key is rotated: add the new one, move the client, remove the old one;
* ``name:sha256:<hex>``: the same, with the key given as the hex SHA-256 of its text, so the file
  holds no usable secret (``printf %s "$KEY" | sha256sum``);
* ``key`` (or ``sha256:<hex>``): a bare key, whose tenant is named ``key-<12 hex>``, a keyed hash
  (HMAC-SHA256 under ``WORLDDRIVE_TENANT_NAME_KEY``) of the key's SHA-256: stable across restarts
  and replicas, and not the key. A bare key cannot contain ``:``.

Without any key the service runs as before: every request is the tenant ``anonymous``, which also
owns every job stored before jobs had owners. A key may be named ``anonymous`` to keep those jobs.

A presented key is hashed once and compared with every configured digest in constant time
(:func:`hmac.compare_digest`), so neither its content nor which entry matched leaks through timing.
No error message quotes an entry (a bare key with a typo in its name part would otherwise be half
printed); messages say where (variable or file and line) and what rule failed.

The file is read again when it changes (checked at most once a second, on the request path), so
keys are added and revoked without a restart; a file that does not parse, or names no key, is
ignored with an error in the log and the previous keys stay in force.
"""

from __future__ import annotations

import hashlib
import hmac
import logging
import os
import threading
import time
from collections.abc import Iterable, Sequence
from dataclasses import dataclass
from pathlib import Path

from worker.jobs import ANONYMOUS, OWNER_PATTERN

log = logging.getLogger(__name__)

MIN_KEY_LENGTH = 8
HASHED = "sha256:"
# Key of the HMAC that names bare keys when WORLDDRIVE_TENANT_NAME_KEY is unset: a fixed, public
# key, so without the setting a bare key's name can be checked against a guessed key.
DEFAULT_NAME_KEY = b"worlddrive tenant name v1"
RELOAD_CHECK_S = 1.0


class KeyConfigError(ValueError):
    """A key entry that breaks a rule; the message says where, never what the entry was."""


@dataclass(frozen=True)
class Tenant:
    """Who a request is: a configured name (``anonymous`` without keys)."""

    name: str

    @property
    def anonymous(self) -> bool:
        return self.name == ANONYMOUS


ANONYMOUS_TENANT = Tenant(ANONYMOUS)


@dataclass(frozen=True)
class KeyEntry:
    """One configured key: its tenant and the SHA-256 of its text."""

    tenant: str
    digest: bytes


def bare_key_name(digest: bytes, name_key: bytes = DEFAULT_NAME_KEY) -> str:
    """The tenant name of a bare key with SHA-256 ``digest``: ``key-`` and 12 hex digits (48 bits) of
    an HMAC-SHA256 of the digest, so the name is stable and says nothing usable about the key."""
    return "key-" + hmac.new(name_key, digest, hashlib.sha256).hexdigest()[:12]


def _hashed(text: str, where: str) -> bytes:
    hex_digest = text.removeprefix(HASHED).lower()
    if len(hex_digest) != 64 or any(char not in "0123456789abcdef" for char in hex_digest):
        raise KeyConfigError(f"{where}: after 'sha256:' give the key's SHA-256 as 64 hex digits")
    return bytes.fromhex(hex_digest)


def _plain(key: str, where: str) -> bytes:
    if len(key) < MIN_KEY_LENGTH:
        raise KeyConfigError(f"{where}: a key needs at least {MIN_KEY_LENGTH} characters")
    return hashlib.sha256(key.encode()).digest()


def parse_entry(text: str, where: str, name_key: bytes = DEFAULT_NAME_KEY) -> KeyEntry:
    """One entry (``name:key``, ``name:sha256:<hex>``, ``key`` or ``sha256:<hex>``; see the module
    docstring). ``where`` (``WORLDDRIVE_API_KEYS entry 2``, ``keys.txt line 5``) prefixes errors."""
    text = text.strip()
    if text.startswith(HASHED):  # a bare hashed key
        digest = _hashed(text, where)
        return KeyEntry(bare_key_name(digest, name_key), digest)
    name, colon, rest = text.partition(":")
    if not colon:  # a bare key
        digest = _plain(text, where)
        return KeyEntry(bare_key_name(digest, name_key), digest)
    if not OWNER_PATTERN.fullmatch(name):
        raise KeyConfigError(
            f"{where}: the tenant name before ':' must be 1-64 letters, digits or '._-' "
            "(a bare key cannot contain ':')"
        )
    digest = _hashed(rest, where) if rest.startswith(HASHED) else _plain(rest, where)
    return KeyEntry(name, digest)


class KeyRing:
    """The configured keys, answering which tenant a presented key belongs to."""

    def __init__(self, entries: Sequence[KeyEntry]) -> None:
        owners: dict[bytes, str] = {}
        for entry in entries:
            other = owners.setdefault(entry.digest, entry.tenant)
            if other != entry.tenant:
                raise KeyConfigError(f"one key is given to two tenants, {other!r} and {entry.tenant!r}")
        self.entries = tuple(entries)
        self.tenants: tuple[str, ...] = tuple(sorted(set(owners.values())))

    def __len__(self) -> int:
        return len(self.entries)

    def match(self, presented: str) -> Tenant | None:
        """The tenant of ``presented``, or None. Every entry is compared, digest against digest, in
        constant time: the work does not depend on the key or on which entry matches."""
        candidate = hashlib.sha256(presented.encode()).digest()
        found: str | None = None
        for entry in self.entries:
            if hmac.compare_digest(candidate, entry.digest):
                found = entry.tenant
        return None if found is None else Tenant(found)


def read_key_file(path: Path, name_key: bytes = DEFAULT_NAME_KEY) -> list[KeyEntry]:
    """The entries of a key file: one per line, blank lines and ``#`` comments skipped."""
    try:
        lines = path.read_text().splitlines()
    except OSError as error:
        raise KeyConfigError(f"WORLDDRIVE_API_KEYS_FILE {path}: cannot read it ({error.strerror})") from error
    entries = [
        parse_entry(line, f"{path} line {number}", name_key)
        for number, line in enumerate(lines, start=1)
        if line.strip() and not line.lstrip().startswith("#")
    ]
    if not entries:
        raise KeyConfigError(f"WORLDDRIVE_API_KEYS_FILE {path}: no keys in it")
    return entries


class KeySource:
    """The key ring of the settings: the variable's entries plus the file's, the file re-read when it
    changes (see the module docstring). ``enabled`` is False when neither is set (no keys: every
    request is ``anonymous``)."""

    def __init__(self, keys: Iterable[str], path: Path | None, name_key: bytes = DEFAULT_NAME_KEY) -> None:
        self.name_key = name_key
        self.path = path
        self._inline = [
            parse_entry(text, f"WORLDDRIVE_API_KEYS entry {number}", name_key)
            for number, text in enumerate(keys, start=1)
        ]
        self.enabled = bool(self._inline) or path is not None
        self._stamp = self._file_stamp()
        self._ring = KeyRing([*self._inline, *self._file_entries()])  # start-up: errors are fatal
        self._lock = threading.Lock()
        self._next_check = time.monotonic() + RELOAD_CHECK_S

    def _file_stamp(self) -> tuple[int, int, int] | None:
        if self.path is None:
            return None
        try:
            stat = os.stat(self.path)
        except OSError:
            return None
        return (stat.st_mtime_ns, stat.st_size, stat.st_ino)

    def _file_entries(self) -> list[KeyEntry]:
        return [] if self.path is None else read_key_file(self.path, self.name_key)

    def ring(self) -> KeyRing:
        """The current keys; the file is checked for changes at most every RELOAD_CHECK_S."""
        if self.path is not None and time.monotonic() >= self._next_check:
            with self._lock:
                if time.monotonic() >= self._next_check:
                    self._next_check = time.monotonic() + RELOAD_CHECK_S
                    self._reload_if_changed()
        return self._ring

    def _reload_if_changed(self) -> None:
        stamp = self._file_stamp()
        if stamp == self._stamp:
            return
        self._stamp = stamp
        try:
            ring = KeyRing([*self._inline, *self._file_entries()])
        except KeyConfigError as error:
            log.error("API keys not reloaded, the previous %d stay in force: %s", len(self._ring), error)
            return
        log.info("API keys reloaded from %s: %d keys of %d tenants", self.path, len(ring), len(ring.tenants))
        self._ring = ring

    def tenant_names(self) -> tuple[str, ...]:
        """The names requests can have now: the configured tenants, or ``anonymous`` without keys."""
        return self.ring().tenants if self.enabled else (ANONYMOUS,)

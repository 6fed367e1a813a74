"""The Dockerfile and compose file match the project: COPY sources exist (and are not dockerignored),
every package is copied, the entry point is an installed console script with a real sub-command and
valid flags, the health check probes a real route on the exposed port, the user is not root, and
compose's commands and WORLDDRIVE_* variables exist."""

from __future__ import annotations

import fnmatch
import json
import shlex
import tomllib
from pathlib import Path

import pytest
import yaml

from worlddrive.cli import build_cli

ROOT = Path(__file__).parents[2]
GLOB_CHARS = set("*?[")


def instructions() -> list[tuple[str, str]]:
    """(INSTRUCTION, arguments) of the Dockerfile, continuation lines joined, comments dropped."""
    lines, current = [], ""
    for raw in (ROOT / "Dockerfile").read_text().splitlines():
        stripped = raw.strip()
        if not current and (not stripped or stripped.startswith("#")):
            continue
        if stripped.startswith("#"):
            continue
        if stripped.endswith("\\"):
            current += stripped[:-1] + " "
            continue
        lines.append(current + stripped)
        current = ""
    return [(line.split(None, 1)[0].upper(), line.split(None, 1)[1] if " " in line else "") for line in lines]


def stages() -> list[dict]:
    """Per FROM: its name and its instructions."""
    out: list[dict] = []
    for name, args in instructions():
        if name == "FROM":
            parts = args.split()
            out.append(
                {"name": parts[2] if len(parts) > 2 and parts[1].upper() == "AS" else None, "steps": []}
            )
        elif out:
            out[-1]["steps"].append((name, args))
    return out


def exec_form(args: str) -> list[str]:
    return json.loads(args) if args.startswith("[") else shlex.split(args)


def copy_sources(args: str) -> tuple[list[str], list[str]]:
    """(flags, sources) of a COPY (the last word is the destination)."""
    words = shlex.split(args)
    flags = [word for word in words if word.startswith("--")]
    paths = [word for word in words if not word.startswith("--")]
    return flags, paths[:-1]


def dockerignore() -> list[str]:
    return [
        line.strip() for line in (ROOT / ".dockerignore").read_text().splitlines()
        if line.strip() and not line.startswith("#")
    ]  # fmt: skip


def pyproject() -> dict:
    return tomllib.loads((ROOT / "pyproject.toml").read_text())


def test_every_copy_source_exists_and_is_in_the_build_context() -> None:
    ignored = dockerignore()
    copies = [(flags, sources) for stage in stages() for name, args in stage["steps"] if name == "COPY"
              for flags, sources in [copy_sources(args)]]  # fmt: skip
    assert copies
    for flags, sources in copies:
        if any(flag.startswith("--from=") for flag in flags):
            continue
        concrete = [source for source in sources if not GLOB_CHARS & set(source)]
        assert concrete, f"COPY {sources}: a COPY of only optional globs fails when they match nothing"
        for source in concrete:
            assert (ROOT / source).exists(), f"COPY source {source} does not exist"
            assert not any(fnmatch.fnmatch(source.rstrip("/"), pattern) for pattern in ignored), source


def test_copy_from_names_a_defined_earlier_stage_and_the_checkpoint_is_shipped() -> None:
    seen: list[str] = []
    checkpoint_copied = False
    for stage in stages():
        for name, args in stage["steps"]:
            if name != "COPY":
                continue
            flags, sources = copy_sources(args)
            for flag in flags:
                if flag.startswith("--from="):
                    assert flag.split("=", 1)[1] in seen, f"COPY {flag}: no such earlier stage"
            checkpoint_copied |= "checkpoint[s]" in sources
        if stage["name"]:
            seen.append(stage["name"])
    assert checkpoint_copied, "the checkpoints/ directory must be copied in (when present)"
    assert len(seen) >= 2, "a multi-stage build"


# Benchmarks and load tests: a source checkout's, not the image's (``worlddrive.cli`` runs without them).
NOT_IN_IMAGE = {"tools"}


def test_every_runtime_package_and_the_readme_are_copied_into_the_build() -> None:
    copied = {
        source.rstrip("/")
        for stage in stages()
        for name, args in stage["steps"]
        if name == "COPY"
        for source in copy_sources(args)[1]
    }
    project = pyproject()
    packages = project["tool"]["setuptools"]["packages"]["find"]["include"]
    for pattern in packages:
        package = pattern.rstrip("*")
        if package in NOT_IN_IMAGE:
            assert package not in copied, f"{package}/ is not needed to serve; keep it out of the image"
        else:
            assert package in copied, f"package {pattern} is not copied into the image"
    assert project["project"]["readme"] in copied and "pyproject.toml" in copied


def test_entry_point_is_an_installed_console_script_with_valid_arguments() -> None:
    steps = stages()[-1]["steps"]
    entrypoint = exec_form(next(args for name, args in steps if name == "ENTRYPOINT"))
    command = exec_form(next(args for name, args in steps if name == "CMD"))
    assert entrypoint[:2] == ["worlddrive", "serve"]
    assert pyproject()["project"]["scripts"]["worlddrive"] == "worlddrive.cli:main"
    parsed = build_cli().parser.parse_args(entrypoint[1:] + command)  # exits (fails) on unknown flags
    assert parsed.host == "0.0.0.0"
    exposed = {int(args.split("/")[0]) for name, args in steps if name == "EXPOSE"}
    assert parsed.port in exposed


def test_healthcheck_probes_readyz_on_the_served_port() -> None:
    from service.app import create_app
    from worlddrive.settings import Settings

    steps = stages()[-1]["steps"]
    healthcheck = next(args for name, args in steps if name == "HEALTHCHECK")
    probe = " ".join(exec_form(healthcheck[healthcheck.index("CMD") + 3 :].strip()))
    assert "http://127.0.0.1:8000/readyz" in probe
    from fastapi.testclient import TestClient

    app = create_app(Settings(_env_file=None, checkpoint=None, simulation_worker="off"))
    response = TestClient(app).get("/readyz")  # lifespan not started: the route answers "not ready"
    assert response.status_code == 503 and response.json()["ready"] is False
    assert TestClient(app).get("/no-such-probe").status_code == 404


def test_runs_as_a_created_non_root_user_and_offers_both_variants() -> None:
    runtime = stages()[-1]["steps"]
    users = [args for name, args in runtime if name == "USER"]
    assert users and users[-1] not in ("root", "0")
    assert any(name == "RUN" and "useradd" in args and users[-1] in args for name, args in runtime)
    text = (ROOT / "Dockerfile").read_text()
    assert "ARG VARIANT=cpu" in text and "cpu)" in text and "cuda)" in text


def test_compose_has_the_api_two_workers_and_redis_with_real_commands_and_settings() -> None:
    from worlddrive.settings import Settings

    compose = yaml.safe_load((ROOT / "compose.yaml").read_text())
    services = compose["services"]
    assert set(services) >= {"api", "worker", "redis"}
    assert services["worker"]["deploy"]["replicas"] == 2
    cli = build_cli()
    worker = services["worker"]
    arguments = worker["entrypoint"][1:] + worker["command"]
    assert worker["entrypoint"][0] == "worlddrive"
    assert cli.parser.parse_args(arguments).queue_url == "redis://redis:6379/0"
    fields = {f"WORLDDRIVE_{name.upper()}" for name in Settings.model_fields}
    for name in ("api", "worker"):
        for variable in services[name].get("environment", {}):
            assert variable in fields, f"compose sets {variable}, which no setting reads"
    assert services["api"]["environment"]["WORLDDRIVE_SIMULATION_WORKER"] == "off"
    assert services["api"]["environment"]["WORLDDRIVE_QUEUE_URL"].startswith("redis://redis:")


@pytest.mark.parametrize("name", ["index.html", "app.js", "app.css"])
def test_page_files_are_package_data(name: str) -> None:
    """The page is served from the installed package, so its files must match package-data patterns."""
    patterns = pyproject()["tool"]["setuptools"]["package-data"]["*"]
    assert any(fnmatch.fnmatch(name, pattern) for pattern in patterns)
    assert (ROOT / "service" / "web" / "static" / name).is_file()

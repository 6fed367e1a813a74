"""The README stays true: its configuration table is the settings, and its curl and Python examples
run against a live server."""

from __future__ import annotations

import os
import re
import shutil
import subprocess
from pathlib import Path

import pytest

from worlddrive.settings import Settings
from worlddrive.settings_doc import markdown_table, readme_table

README = Path(__file__).parents[2] / "README.md"


def code_block(language: str, containing: str) -> str:
    blocks = re.findall(rf"```{language}\n(.*?)```", README.read_text(), re.S)
    matches = [block for block in blocks if containing in block]
    assert len(matches) == 1, f"expected one {language} block with {containing!r}"
    return matches[0]


def test_configuration_table_is_generated_from_the_settings() -> None:
    table = readme_table(README.read_text())
    assert table == markdown_table(), "run: python -m worlddrive.settings_doc README.md"
    for name in Settings.model_fields:
        assert f"`WORLDDRIVE_{name.upper()}`" in table


def test_python_example_runs(base_url: str, tmp_path, monkeypatch, capsys) -> None:
    source = code_block("python", "httpx.Client")
    monkeypatch.setenv("WORLDDRIVE_URL", base_url)
    monkeypatch.chdir(tmp_path)
    exec(compile(source, "README.md:python", "exec"), {"__name__": "readme_example"})
    printed = capsys.readouterr().out
    assert "selected" in printed and "frames" in printed
    assert (tmp_path / "future.mp4").read_bytes()[4:8] == b"ftyp"


@pytest.mark.skipif(shutil.which("curl") is None, reason="curl is not installed")
def test_curl_example_runs(base_url: str, tmp_path) -> None:
    script = code_block("bash", "curl -s $BASE/plan")
    result = subprocess.run(
        ["bash", "-euo", "pipefail", "-c", script],
        cwd=tmp_path,
        env={**os.environ, "BASE": base_url},
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert result.returncode == 0, result.stderr + result.stdout
    assert "driving_command" in result.stdout and '"status":"queued"' in result.stdout
    assert (tmp_path / "future.mp4").read_bytes()[4:8] == b"ftyp"

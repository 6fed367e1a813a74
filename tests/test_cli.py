import sys

from worlddrive.cli import build_cli, main


def test_help_lists_groups(capsys):
    assert main([]) == 2
    out = capsys.readouterr().out
    for group in ("bench", "eval", "train"):
        assert group in out


def test_the_tools_commands_are_listed_in_a_source_checkout(capsys):
    assert main(["bench"]) == 2
    out = capsys.readouterr().out
    for command in ("model", "plan", "simulate", "simulate-faults"):
        assert command in out


def test_without_the_tools_package_serve_and_worker_remain(monkeypatch, capsys):
    """The service image omits tools/: the command line must still build, without bench and loadtest."""
    for name in [name for name in sys.modules if name == "tools" or name.startswith("tools.")]:
        monkeypatch.delitem(sys.modules, name)
    monkeypatch.setitem(sys.modules, "tools", None)  # import tools -> ModuleNotFoundError(name="tools")
    cli = build_cli()
    assert cli.parser.parse_args(["serve", "--port", "9000"]).port == 9000
    assert cli.parser.parse_args(["worker"]).command == "worker"
    assert main([]) == 2
    assert "loadtest" not in capsys.readouterr().out


def test_building_the_command_line_imports_no_torch():
    """``worlddrive --help`` stays fast: only the handlers import the model, the app and the worker."""
    import subprocess

    code = "import sys; from worlddrive.cli import build_cli; build_cli(); print('torch' in sys.modules)"
    result = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert result.stdout.strip() == "False", result.stderr

"""The ``worlddrive eval`` commands: their flags, and what building and importing them pulls in."""

from __future__ import annotations

import subprocess
import sys

from worlddrive.cli import build_cli


def _run(code: str) -> None:
    subprocess.run([sys.executable, "-c", code], check=True)


def test_eval_commands_parse_their_flags():
    parser = build_cli().parser
    args = parser.parse_args(["eval", "plan", "--samples", "5", "--json", "--compare", "a=b"])
    assert args.samples == 5 and args.compare == ["a=b"]
    assert args.checkpoint == "checkpoints/worlddrive-cpu" and args.metric == "pdms"
    args = parser.parse_args(["eval", "world-model", "--no-fid-fvd", "--json-out", "r.json"])
    assert (args.fid_fvd, args.json_out, args.samples) == (False, "r.json", 32)
    args = parser.parse_args(["eval", "planner-heads", "--split", "val"])
    assert (args.split, args.samples, args.threads) == ("val", 300, 2)


def test_eval_world_model_names_a_split_the_data_does_not_have(capsys):
    from worlddrive.cli import main

    assert main(["eval", "world-model", "--split", "navtest", "--samples", "1"]) == 2
    assert "--split 'navtest': the procedural benchmark has" in capsys.readouterr().err


def test_building_the_command_line_imports_no_torch():
    _run(
        "import sys, worlddrive.cli; worlddrive.cli.build_cli(); "
        "assert 'torch' not in sys.modules, 'torch imported'"
    )


def test_the_evaluations_import_no_training_code():
    _run(
        "import sys, model.evaluation.cli, model.evaluation.plan, model.evaluation.world_model, "
        "model.evaluation.planner_heads; "
        "loaded = sorted(m for m in sys.modules if m.startswith('model.training')); "
        "assert not loaded, loaded"
    )

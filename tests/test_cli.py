from worlddrive.cli import main


def test_help_lists_groups(capsys):
    assert main([]) == 2
    out = capsys.readouterr().out
    for group in ("bench", "eval", "train"):
        assert group in out

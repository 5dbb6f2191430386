"""The `shera-dask` dispatcher: sub-commands, the default job, one-line errors."""

import pytest

from shera_dask.cli import COMMANDS, build_parser, main


def test_every_command_is_registered():
    choices = build_parser()._subparsers._group_actions[0].choices
    assert set(choices) == {c.replace("_", "-") for c in COMMANDS}


def test_options_alone_go_to_the_main_job(capsys):
    # no sub-command: the arguments are the `run` command's (here an invalid one, so nothing runs)
    assert main(["--workers", "0", "--out", "unused.zarr"]) == 2
    err = capsys.readouterr().err
    assert err.startswith("shera-dask run: error:") and "cluster.workers" in err and "Traceback" not in err


def test_version_and_help(capsys):
    with pytest.raises(SystemExit) as exc:
        main(["--version"])
    assert exc.value.code == 0 and "shera-dask" in capsys.readouterr().out

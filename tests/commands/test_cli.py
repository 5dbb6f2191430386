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


STEM = "shera/147246.0_150.416558_1.998697"


def _simulate_args(tmp_path, **change):
    """A valid `simulate` command on copies of the bundled SHERA files, with some options changed."""
    import shutil

    from shera_dask.catalog import bundled_path

    files = {}
    for key, suffix in (("image", "_masknoise.fits"), ("psf", ".psf.fits"), ("target", ".sdsspsf.fits")):
        files[key] = str(tmp_path / f"{key}.fits")
        shutil.copy(bundled_path(STEM + suffix), files[key])
    args = {"--image": files["image"], "--psf": files["psf"], "--pixel-scale": "0.03",
            "--target-psf": files["target"], "--target-psf-bias": "1000", "--target-scale": "0.396",
            "--size": "15", "--out": str(tmp_path / "out.fits")}
    args.update({k: v.format(tmp=tmp_path, **files) for k, v in change.items()})
    return ["simulate", *[t for kv in args.items() for t in kv]], files


def _bad_files(tmp_path):
    import numpy as np
    from astropy.io import fits

    from shera_dask.catalog import bundled_path

    data = bundled_path(STEM + "_masknoise.fits").read_bytes()
    (tmp_path / "cut_header.fits").write_bytes(data[:20000])
    (tmp_path / "cut_data.fits").write_bytes(data[:2880 * 20])
    fits.writeto(tmp_path / "zero.fits", np.zeros((40, 40)))
    (tmp_path / "folder").mkdir()


#: (options changed, words of the one-line error)
SIMULATE_BAD = [
    ({"--out": "{image}"}, "is the --image input file"),
    ({"--out": "{tmp}/./psf.fits"}, "is the --psf input file"),
    ({"--out": "{target}"}, "is the --target-psf input file"),
    ({"--image": "{tmp}/cut_header.fits"}, "corrupt"),
    ({"--image": "{tmp}/cut_data.fits"}, "truncated"),
    ({"--image": "{tmp}/zero.fits"}, "total flux is 0"),
    ({"--flux": "-3"}, "--flux -3"),
    ({"--out": "{tmp}/missing/out.fits"}, "does not exist"),
    ({"--out": "{tmp}/folder"}, "is a folder"),
    ({"--target-psf": "gauss:0.8"}, "unknown profile 'gauss'"),
]


@pytest.mark.parametrize("change, words", SIMULATE_BAD, ids=[w for _, w in SIMULATE_BAD])
def test_simulate_bad_input_is_one_line_and_touches_no_input(tmp_path, capsys, change, words):
    _bad_files(tmp_path)
    argv, files = _simulate_args(tmp_path, **change)
    before = {k: open(p, "rb").read() for k, p in files.items()}
    rc = main(argv)
    err = capsys.readouterr().err
    errors = [line for line in err.splitlines() if ": error:" in line]
    assert rc == 2 and "Traceback" not in err and words in err, err
    assert len(errors) == 1 and errors[0].startswith("shera-dask simulate: error:")
    assert all(line.startswith("shera-dask simulate: ") for line in err.strip().splitlines())  # notes included
    assert {k: open(p, "rb").read() for k, p in files.items()} == before


def test_bad_input_through_the_installed_command_has_no_traceback(tmp_path):
    """The real process: warnings as one-line notes, errors as one line, for a sweep of bad inputs."""
    import subprocess
    import sys
    from pathlib import Path

    _bad_files(tmp_path)
    bad_yaml = tmp_path / "bad.yaml"
    bad_yaml.write_text("target:\n  psf: {kind: kolmogorov, fwhm: '0.8 arcsec', scale: 0.2}\n")
    runs = [
        _simulate_args(tmp_path, **{"--image": "{tmp}/cut_data.fits"})[0],
        _simulate_args(tmp_path, **{"--out": "{image}"})[0],
        ["run", str(bad_yaml), "--out", str(tmp_path / "x.zarr")],
        ["validate", "--galaxies", "0", "--out", str(tmp_path / "v")],
        ["validate", "--catalog", "/nonexistent", "--out", str(tmp_path / "v")],
        ["fit", str(tmp_path / "no.zarr")],
    ]
    env = {**__import__("os").environ, "PYTHONPATH": str(Path(__file__).resolve().parents[2])}
    for argv in runs:
        proc = subprocess.run([sys.executable, "-m", "shera_dask", *argv], capture_output=True, text=True,
                              env=env, timeout=120)
        assert proc.returncode == 2, (argv, proc.stderr)
        assert "Traceback" not in proc.stderr and "Warning:" not in proc.stderr, (argv, proc.stderr)
        assert all(line.startswith(f"shera-dask {argv[0]}: ") for line in proc.stderr.strip().splitlines()), \
            (argv, proc.stderr)
    assert not (tmp_path / "x.zarr").exists() and not (tmp_path / "v").exists()


def _subparsers():
    return build_parser()._subparsers._group_actions[0].choices


@pytest.mark.parametrize("name", sorted(c.replace("_", "-") for c in COMMANDS))
def test_help_is_plain_complete_and_says_defaults_once(name):
    parser = _subparsers()[name]
    text = parser.format_help()
    assert "``" not in text and ":func:" not in text and ":mod:" not in text
    assert "(default: None)" not in text and "(default: False)" not in text
    for action in parser._actions:
        if action.help == "==SUPPRESS==" or action.dest == "help":
            continue
        assert action.help, f"{name} {action.option_strings or action.dest} has no help"
    # no option says its default twice ("(default: X) (default: X)")
    flat = " ".join(text.split())
    assert "(default: the paper's section 4.1 rule) (default" not in flat
    for chunk in flat.split("--")[1:]:
        assert chunk.count("(default:") <= 1, chunk


def test_validate_tests_option_lists_what_is_accepted(tmp_path, capsys):
    from shera_dask.commands.validate import TESTS
    from shera_dask.validation import VALIDATION_TESTS

    assert TESTS == VALIDATION_TESTS
    assert ",".join(VALIDATION_TESTS) in " ".join(_subparsers()["validate"].format_help().split())
    assert main(["validate", "--tests", "rotation_pixel", "--out", str(tmp_path / "v")]) == 2
    assert "unknown validation test(s) 'rotation_pixel'" in capsys.readouterr().err


def test_metadata_only_sample_is_not_offered_as_runnable(tmp_path, capsys):
    assert "cosmos23.5: metadata only" in " ".join(_subparsers()["info"].format_help().split())
    config = tmp_path / "c.yaml"
    config.write_text("catalog: cosmos23.5\n")
    assert main(["run", str(config), "--out", str(tmp_path / "x.zarr")]) == 2
    err = capsys.readouterr().err
    assert "'cosmos23.5' is metadata only" in err and not (tmp_path / "x.zarr").exists()
    assert main(["validate", "--catalog", "cosmos23.5", "--out", str(tmp_path / "v")]) == 2
    assert "metadata only" in capsys.readouterr().err and not (tmp_path / "v").exists()

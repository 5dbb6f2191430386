"""The Python API (``shera_dask.__all__``): the README's example run for real, against the command line.

The README's "Python" example (4 bundled galaxies, 3 shears x 2 rotations, noiseless, a local
cluster of 1 worker) is read from README.md and executed as it stands, in a temporary folder
(its store path is relative), so that the documentation cannot drift from what is tested.  The
same configuration run through ``shera-dask run`` and fitted by ``shera-dask fit`` must give
bit-identical measurements and the very same m, c.
"""

from __future__ import annotations

import ast
import importlib
import json
import subprocess
import sys
import types
from pathlib import Path

import numpy as np
import pytest
import xarray as xr
import yaml

import shera_dask as sd
from shera_dask.cli import build_parser
from shera_dask.cli import main as cli_main
from shera_dask.config import RunConfig
from shera_dask.errors import ConfigError

REPO = Path(__file__).resolve().parents[1]
#: the public names the README example may use, and the module that defines each public function
EXAMPLE_NAMES = {"load_config", "run", "open_measurements", "fit_shear_bias"}
DEFINED_IN = {
    "simulate": "shera_dask.simulation",
    "measure": "shera_dask.measurement.api",
    "metacal_images": "shera_dask.metacal",
    "load_config": "shera_dask.config.run",
    "run": "shera_dask.workflow.job",
    "open_results": "shera_dask.store",
    "open_measurements": "shera_dask.results",
    "fit_shear_bias": "shera_dask.calibration.fit",
}
FIT_KEYS = ("m1", "m2", "c1", "c2", "m1_err", "m2_err", "c1_err", "c2_err")


def readme_example() -> str:
    """The first ``python`` code block of README.md's "## Python" section."""
    text = (REPO / "README.md").read_text()
    assert text.count("\n## Python\n") == 1
    section = text.split("\n## Python\n", 1)[1].split("\n## ", 1)[0]
    return section.split("```python\n", 1)[1].split("\n```", 1)[0] + "\n"


@pytest.fixture(scope="module")
def readme_run(tmp_path_factory):
    """The README example executed as a script (``__name__ == "__main__"``) in a fresh folder."""
    folder = tmp_path_factory.mktemp("readme")
    namespace = {"__name__": "__main__"}
    with pytest.MonkeyPatch.context() as mp:
        mp.chdir(folder)
        exec(compile(readme_example(), str(REPO / "README.md"), "exec"), namespace)
    return folder, namespace


def _measurements(path):
    """Every variable and coordinate of a store's root as bytes (the config attribute, naming the store, aside)."""
    ds = xr.open_zarr(str(path))
    return {name: (np.asarray(ds[name].values).dtype, np.ascontiguousarray(ds[name].values).tobytes())
            for name in ds.variables}


def _fit_lines(text: str) -> list[str]:
    """The m/c lines of a run summary's noiseless table."""
    return [line for line in text.splitlines() if line.strip().startswith(("m1 =", "m2 ="))]


def test_readme_example_uses_only_the_public_api():
    tree = ast.parse(readme_example())
    imports = [n for n in ast.walk(tree) if isinstance(n, (ast.Import, ast.ImportFrom))]
    assert [(a.name, a.asname) for n in imports for a in n.names] == [("shera_dask", "sd")]
    assert not any(isinstance(n, ast.ImportFrom) for n in imports)
    used = {n.attr for n in ast.walk(tree)
            if isinstance(n, ast.Attribute) and isinstance(n.value, ast.Name) and n.value.id == "sd"}
    assert used == EXAMPLE_NAMES


def test_readme_example_runs_and_matches_the_command_line(readme_run, tmp_path, capsys):
    folder, ns = readme_run
    cfg, summary, ds, result = ns["cfg"], ns["summary"], ns["ds"], ns["result"]
    store = folder / cfg.out
    assert not Path(cfg.out).is_absolute() and store.is_dir()      # the example's store, in its folder
    assert Path(summary.store) == store.resolve() and summary.n_galaxies == 4 and not summary.errors
    assert isinstance(ds, xr.Dataset) and ds.attrs["estimator"] == "regauss"
    assert int(result.n_galaxies) == 2                             # README: "2 pass the resolution cut"

    # the same configuration through the command line: `shera-dask run CONFIG.yaml --out OTHER`
    conf = tmp_path / "readme.yaml"
    conf.write_text(yaml.safe_dump({k: v for k, v in cfg.to_dict().items() if k != "out"}))
    other = tmp_path / "cli.zarr"
    capsys.readouterr()
    assert cli_main(["run", str(conf), "--out", str(other), "--quiet"]) == 0
    printed = capsys.readouterr().out
    assert _measurements(other) == _measurements(store)
    assert json.loads(xr.open_zarr(str(other)).attrs["config"]) == {**cfg.to_dict(), "out": str(other)}
    # the summary's fit is the README's fit, to the printed digits (the same function, default cuts)
    assert _fit_lines(printed) == _fit_lines(str(summary)) and len(_fit_lines(printed)) == 2
    # `shera-dask fit OTHER --json` gives exactly the m, c the example computed
    assert cli_main(["fit", str(other), "--json", "--no-save"]) == 0
    fitted = json.loads(capsys.readouterr().out)
    assert fitted["estimator"] == "regauss" and fitted["n_galaxies"] == int(result.n_galaxies)
    for key in FIT_KEYS:
        assert fitted[key] == float(result[key]), key
        assert np.isfinite(fitted[key]), key


def test_run_takes_a_configuration_file(readme_run, tmp_path):
    """``sd.run(PATH)`` reads the file as ``load_config`` does, and writes the same measurements."""
    from distributed import Client

    folder, ns = readme_run
    conf = tmp_path / "run.json"
    conf.write_text(json.dumps({**ns["cfg"].to_dict(), "out": str(tmp_path / "from-file.zarr")}))
    with Client(processes=False, n_workers=1, threads_per_worker=1, dashboard_address=None) as client:
        summary = sd.run(str(conf), client=client, progress=False)
    assert Path(summary.store) == (tmp_path / "from-file.zarr").resolve()
    assert _measurements(tmp_path / "from-file.zarr") == _measurements(folder / ns["cfg"].out)


MAPPING = {
    "catalog": "bundled",
    "galaxies": 3,
    "target": {"psf": {"kind": "moffat", "fwhm": 0.7, "beta": 3.0, "scale": 0.2}, "stamp_size": 35,
               "zeropoint": 29.0},
    "shears": [[0.01, 0.0], [0.0, 0.01]],
    "rotations": [0, 90],
    "noise": {"kind": "white", "variance": 0.3, "realizations": 2},
    "measurement": {"estimators": ["regauss", "ksb"]},
    "seed": 3,
    "batch_size": 2,
    "out": "api.zarr",
    "cluster": {"kind": "local", "workers": 1},
}


def test_load_config_of_a_mapping_equals_that_of_its_file_and_the_command_lines(tmp_path):
    from shera_dask.commands.run import config_from_args

    given = json.loads(json.dumps(MAPPING))
    cfg = sd.load_config(given)
    assert isinstance(cfg, RunConfig) and given == MAPPING                 # the mapping is not changed
    assert (cfg.galaxies, cfg.seed, cfg.batch_size, cfg.out) == (3, 3, 2, "api.zarr")
    assert cfg.shears == ((0.01, 0.0), (0.0, 0.01)) and cfg.target.stamp_size == 35
    assert [e.name for e in cfg.estimators()] == ["regauss", "ksb"]
    (tmp_path / "c.yaml").write_text(yaml.safe_dump(MAPPING))
    (tmp_path / "c.json").write_text(json.dumps(MAPPING))
    assert sd.load_config(tmp_path / "c.yaml") == cfg
    assert sd.load_config(str(tmp_path / "c.json")) == cfg
    assert sd.load_config(types.MappingProxyType(MAPPING)) == cfg          # any Mapping
    assert config_from_args(build_parser().parse_args(["run", str(tmp_path / "c.yaml")])) == cfg
    # overrides as the command line's flags
    assert sd.load_config(MAPPING, seed=9, **{"cluster.workers": 2}) == cfg.replace(
        seed=9, cluster={"kind": "local", "workers": 2})
    # no source: the defaults `shera-dask run` runs
    assert sd.load_config() == config_from_args(build_parser().parse_args(["run"])) == RunConfig()


@pytest.mark.parametrize("bad, key", [
    ({"galaxys": 4}, "'galaxys': unknown key (did you mean 'galaxies'?)"),
    ({"target": {"stamp": 41}}, "'target.stamp': unknown key"),
    ({"noise": {"kind": "white", "variance": -1.0}}, "'noise.variance'"),
])
def test_a_bad_key_is_a_config_error_naming_it(tmp_path, bad, key):
    with pytest.raises(ConfigError) as exc:
        sd.load_config(bad)
    assert key in str(exc.value)
    (tmp_path / "bad.yaml").write_text(yaml.safe_dump(bad))
    with pytest.raises(ConfigError) as from_file:
        sd.load_config(tmp_path / "bad.yaml")
    assert str(from_file.value) == str(exc.value)
    with pytest.raises(ConfigError) as from_run:                            # refused before anything is made
        sd.run({**bad, "out": str(tmp_path / "never.zarr")}, progress=False)
    assert key in str(from_run.value) and not (tmp_path / "never.zarr").exists()


def test_every_public_name_resolves_to_its_defining_function():
    assert set(sd.__all__) == {"__version__", *DEFINED_IN}
    assert set(sd.__all__) <= set(dir(sd))
    for name, module in DEFINED_IN.items():
        function = getattr(sd, name)
        assert function is getattr(importlib.import_module(module), name) and function.__module__ == module
        doc = function.__doc__ or ""
        assert "Parameters\n    ----------" in doc and "Returns\n    -------" in doc, name
    with pytest.raises(AttributeError, match="no attribute 'nothing'"):
        sd.nothing  # noqa: B018
    namespace: dict = {}
    exec("from shera_dask import *", namespace)
    assert {n for n in namespace if not n.startswith("__")} | {"__version__"} == set(sd.__all__)


def test_the_library_needs_no_command_module():
    """``import shera_dask`` imports nothing else; a Python run's reading and fitting import no command module;
    the helpers moved to shera_dask.results are not left behind in the fit command."""
    from shera_dask.commands import fit as fit_command

    for name in ("open_measurements", "estimator_view", "save_result", "default_estimator",
                 "unfinished_repair", "with_sigma_e_of_the_estimate"):
        found = getattr(fit_command, name, None)  # the command may import them, not define them
        assert found is None or found.__module__ == "shera_dask.results", name
    code = ("import sys, shera_dask; first = sorted(m for m in sys.modules if m.startswith(('shera_dask', 'numpy')));"
            "shera_dask.load_config, shera_dask.run, shera_dask.open_measurements, shera_dask.fit_shear_bias;"
            "print(first, [m for m in sys.modules if m.startswith(('shera_dask.commands', 'shera_dask.cli'))])")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True,
                         cwd=REPO).stdout.strip()
    assert out == "['shera_dask'] []"

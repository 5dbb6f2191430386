"""``shera-dask cluster-script``: print the batch job script a run would submit.

Nothing is submitted: the script is rendered by dask-jobqueue from the Dask
configuration (``jobqueue.<kind>``), the run configuration's ``cluster:``
section (``--config``) and the options given here, in increasing priority.
"""

from __future__ import annotations

import argparse
import sys

import yaml

from ..cluster import job_script
from ..config import JOBQUEUE_KINDS, ClusterConfig
from ..errors import ConfigError
from . import add_command

#: command-line flags that map one-to-one onto dask-jobqueue options
_FLAG_OPTIONS = ("cores", "memory", "processes", "walltime", "queue", "account", "interface")


def add_parser(subparsers) -> argparse.ArgumentParser:
    p = add_command(subparsers, "cluster-script",
                    "Print the batch job script a run would submit, without submitting it. Options come from the "
                    "Dask configuration (jobqueue.<kind>), then the run configuration's cluster: section, then "
                    "these flags.")
    p.add_argument("--cluster", default=None, choices=sorted(JOBQUEUE_KINDS),
                   help="batch system (default: the config file's cluster.kind)")
    p.add_argument("config", nargs="?", default=None, metavar="CONFIG.yaml",
                   help="run configuration whose cluster: section is the starting point")
    p.add_argument("--config", dest="config_option", default=None, metavar="CONFIG.yaml",
                   help=argparse.SUPPRESS)  # same as the positional argument
    p.add_argument("--jobs", type=int, default=None, help="number of jobs a run would submit (reported on stderr)")
    p.add_argument("--cores", type=int, default=None, help="cores per job")
    p.add_argument("--memory", default=None, help="memory per job, e.g. 8GB")
    p.add_argument("--processes", type=int, default=None, help="Dask worker processes per job")
    p.add_argument("--walltime", default=None, help="walltime per job, e.g. 01:00:00")
    p.add_argument("--queue", default=None, help="queue / partition")
    p.add_argument("--account", default=None, help="account / project to charge")
    p.add_argument("--interface", default=None, help="network interface of the workers, e.g. ib0")
    p.add_argument("--option", action="append", default=[], metavar="KEY=VALUE",
                   help="any other dask-jobqueue option; VALUE is parsed as YAML "
                        "(e.g. --option 'job_extra_directives=[\"--exclusive\"]'); repeatable")
    p.set_defaults(func=run)
    return p


def _cluster_section(path: str | None) -> dict:
    if path is None:
        return {}

    try:
        with open(path) as f:
            doc = yaml.safe_load(f) or {}
    except OSError as exc:
        raise ConfigError(f"cannot read {path}: {exc.strerror}") from None
    except yaml.YAMLError as exc:
        raise ConfigError(f"{path} is not valid YAML: {exc}") from None
    if not isinstance(doc, dict):
        raise ConfigError(f"{path}: expected a mapping at the top level")
    section = doc.get("cluster", {}) or {}
    if isinstance(section, str):
        section = {"kind": section}
    if not isinstance(section, dict):
        raise ConfigError(f"{path}: cluster: must be a mapping")
    return dict(section)


def _parse_option(text: str) -> tuple[str, object]:
    key, sep, value = text.partition("=")
    if not sep or not key.strip():
        raise ConfigError(f"--option expects KEY=VALUE, got {text!r}")
    try:
        parsed = yaml.safe_load(value) if value.strip() else None
    except yaml.YAMLError:
        parsed = value
    return key.strip(), parsed


def cluster_config_from_args(args) -> ClusterConfig:
    """The :class:`ClusterConfig` the command line describes."""
    if args.config and getattr(args, "config_option", None):
        raise ConfigError("give the run configuration once (positional or --config)")
    section = _cluster_section(args.config or getattr(args, "config_option", None))
    options = dict(section.get("options") or {})
    for text in args.option:
        key, value = _parse_option(text)
        options[key] = value
    for name in _FLAG_OPTIONS:
        value = getattr(args, name)
        if value is not None:
            options[name] = value
    section["options"] = options
    if args.cluster is not None:
        section["kind"] = args.cluster
    if args.jobs is not None:
        section.pop("min_jobs", None)
        section.pop("max_jobs", None)
        section["jobs"] = args.jobs
    section.setdefault("kind", "slurm")
    config = ClusterConfig.from_dict(section)
    if not config.is_jobqueue:
        raise ConfigError(
            f"cluster-script needs a batch system ({', '.join(JOBQUEUE_KINDS)}), not {config.kind!r}"
        )
    return config


def run(args) -> int:
    config = cluster_config_from_args(args)
    print(job_script(config), end="")
    if config.min_jobs is not None:
        count = f"between {config.min_jobs} and {config.max_jobs} (adaptive)"
    else:
        count = str(config.jobs or 1)
    print(f"shera-dask: a run submits {count} job(s) with this script", file=sys.stderr)
    return 0

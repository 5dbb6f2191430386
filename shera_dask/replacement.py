"""Where a run writes its store, and how ``run --overwrite`` replaces one without ever losing it.

:func:`plan_output` decides, before anything is written, what a run does with its
output path ``X`` (:class:`OutputPlan`):

* ``create``: ``X`` does not exist (or is an empty folder): the store is built there;
* ``resume``: ``X`` is a store (``--resume``): its unfinished batches are computed there;
* ``overwrite``: ``X`` is a store (``--overwrite``): the new store is built beside it, in
  the hidden folder ``.X.new`` (:func:`replacement_path`), while the old one stays
  untouched in place; when every batch of the new one is written, :func:`swap_in`
  renames the old store to ``.X.old`` and the new one to ``X``, then deletes
  ``.X.old`` (Ctrl-C waits for those three steps), so that nothing is left beside
  ``X``; a replacement left unfinished by an interruption or a failure is kept
  at ``.X.new``;
* ``continue``: ``--overwrite --resume``: the unfinished replacement ``.X.new`` is
  completed (like ``resume``, it must have the same configuration) and swapped in.

A new ``--overwrite`` discards an unfinished replacement first; a plain ``--resume``
works on ``X`` itself and leaves ``.X.new`` alone.  The commands' messages say where
each store is and how to finish or discard the replacement (:func:`interruption_message`,
:func:`failure_note`).  The caller holds the store's lock (:mod:`shera_dask.lock`) throughout.
"""

from __future__ import annotations

import contextlib
import json
import shutil
import signal
import threading
import warnings
from dataclasses import dataclass
from pathlib import Path

from .errors import ConfigError, command_line
from .store import (
    CALIBRATION_GROUP,
    MEASUREMENTS_GROUP,
    completed_mask,
    is_store,
    measurement_groups,
)

ACTIONS = ("create", "resume", "overwrite", "continue")


def replacement_path(path: str | Path) -> Path:
    """Where the replacement of store ``path`` is built: ``.<name>.new`` beside it."""
    path = Path(path)
    return path.with_name(f".{path.name}.new")


def trash_path(path: str | Path) -> Path:
    """Where the old store waits for deletion during the swap: ``.<name>.old`` beside it."""
    path = Path(path)
    return path.with_name(f".{path.name}.old")


def _empty_or_absent(path: Path) -> bool:
    return not path.exists() or (path.is_dir() and not any(path.iterdir()))


def prepare_output(path: str | Path, *, resume: bool = False, overwrite: bool = False) -> str:
    """What a run does with its output path (one of :data:`ACTIONS`); nothing is created or deleted.

    Raises
    ------
    ConfigError
        The path exists, is not empty and neither ``resume`` nor ``overwrite``
        was asked for; it exists and is not a shera-dask store (the same line
        whatever was asked for: it is never resumed nor deleted); ``resume``
        with ``overwrite`` when no replacement is under way.
    NothingToResume
        ``resume`` (alone) of a path that does not exist or is an empty folder.
    """
    path = Path(path)
    if resume and overwrite:
        fresh = replacement_path(path)
        if is_store(fresh):
            return "continue"
        if fresh.exists():
            raise ConfigError(f"cannot resume the replacement of {str(path)!r}: {str(fresh)!r} is not a "
                              "shera-dask Zarr store; remove it yourself")
        raise ConfigError(f"no replacement of {str(path)!r} is under way (no {fresh.name} beside it) to resume: "
                          "pass --overwrite alone to start one, or --resume alone to complete the store itself")
    if _empty_or_absent(path):
        if resume:
            what = "does not exist" if not path.exists() else "is an empty folder"
            raise NothingToResume(f"nothing to resume: {str(path)!r} {what}; start the run without --resume")
        return "create"
    if not is_store(path):
        # whatever was asked for: a folder or file that is not a store is never resumed or replaced
        raise ConfigError(f"output path {str(path)!r} exists and is not a shera-dask Zarr store (it is never "
                          "resumed or replaced): choose another --out, or move it away yourself")
    if resume:
        return "resume"
    if overwrite:
        return "overwrite"
    raise ConfigError(f"output path {str(path)!r} exists and is not empty; pass --resume to complete "
                      "that run or --overwrite to replace it")


class NothingToResume(ConfigError):
    """``--resume`` of an output path that does not exist (or is empty); the command line
    appends the command without ``--resume`` (:attr:`suggest_again`)."""

    #: the command line ends the message with ``: `COMMAND``` (the command as typed, without --resume)
    suggest_again = True


@dataclass
class OutputPlan:
    """What a run does with its output (:func:`plan_output`).

    Attributes
    ----------
    action : str
        One of :data:`ACTIONS`.
    target : Path
        The store (resolved).
    build : Path
        Where the run writes: ``target``, or its replacement ``.X.new``.
    shown : str
        The store's path as the user gave it (messages).
    swapped : bool
        The replacement has been swapped in.
    """

    action: str
    target: Path
    build: Path
    shown: str
    swapped: bool = False

    @property
    def replacing(self) -> bool:
        """Whether the run builds a replacement beside the store."""
        return self.build != self.target

    @property
    def resumes(self) -> bool:
        """Whether the run completes an existing store (``resume``, ``continue``)."""
        return self.action in ("resume", "continue")

    @property
    def shown_build(self) -> str:
        """The replacement's path, written like :attr:`shown`."""
        return str(replacement_path(self.shown)) if self.replacing else self.shown


def plan_output(path: str | Path, *, resume: bool = False, overwrite: bool = False,
                shown: str | None = None) -> OutputPlan:
    """The :class:`OutputPlan` of a run writing ``path`` (call it holding the store's lock).

    A swap cut short by the end of the process (it is never cut short by Ctrl-C)
    is completed or undone first, with a note: the old store left at ``.X.old``
    beside a complete ``X`` is deleted; beside no ``X``, the complete new store
    ``.X.new`` is moved in (or, without one, the old store moved back).
    """
    target = Path(path)
    shown = str(shown if shown is not None else path)
    _finish_cut_swap(target, shown)
    action = prepare_output(target, resume=resume, overwrite=overwrite)
    build = replacement_path(target) if action in ("overwrite", "continue") else target
    if action == "overwrite" and build.exists() and not is_store(build):
        raise ConfigError(f"cannot build the replacement of {shown!r}: {str(build)!r} exists and is not a "
                          "shera-dask Zarr store; remove it yourself")
    return OutputPlan(action, target, build, shown)


def _finish_cut_swap(target: Path, shown: str) -> None:
    old, fresh = trash_path(target), replacement_path(target)
    if not old.exists():
        return
    if is_store(target):
        shutil.rmtree(old, ignore_errors=True)
        warnings.warn(f"{shown}: deleted {old.name}, the old store of a replacement whose swap was cut short",
                      UserWarning, stacklevel=3)
        return
    if target.exists():
        return  # something else is at the target: leave both alone (prepare_output explains)
    try:
        complete = is_store(fresh) and bool(completed_mask(fresh).all())
    except Exception:  # noqa: BLE001 - an unreadable replacement is not complete
        complete = False
    if complete:
        fresh.rename(target)
        shutil.rmtree(old, ignore_errors=True)
        warnings.warn(f"{shown}: completed the swap of a replacement that was cut short (the new store is in "
                      "place, the old one deleted)", UserWarning, stacklevel=3)
    elif is_store(old):
        old.rename(target)
        warnings.warn(f"{shown}: moved the old store back in place from {old.name} (a replacement's swap was "
                      "cut short before the new store was complete)", UserWarning, stacklevel=3)


def discard_replacement(plan: OutputPlan) -> bool:
    """Delete an unfinished replacement before a new ``--overwrite`` builds its own; True if there was one."""
    if plan.action == "overwrite" and plan.build.exists():
        shutil.rmtree(plan.build)
        return True
    return False


def dropped_groups(plan: OutputPlan, estimator_names) -> list[str]:
    """The groups of the old store that its replacement will not have.

    ``measurements/<name>`` groups of estimators the new run does not run (added by
    ``shera-dask measure``, or of the old run's configuration) and every
    ``calibration/*`` fit.
    """
    if plan.action not in ("overwrite", "continue"):
        return []
    keep = set(estimator_names)
    out = [f"{MEASUREMENTS_GROUP}/{n}" for n in measurement_groups(plan.target) if n not in keep]
    fits = plan.target / CALIBRATION_GROUP
    if fits.is_dir():
        for meta in sorted(fits.rglob("zarr.json")):
            folder = meta.parent
            if folder != fits and _node_type(folder) == "group" and any(
                    _node_type(child) == "array" for child in folder.iterdir() if child.is_dir()):
                out.append(f"{CALIBRATION_GROUP}/{folder.relative_to(fits).as_posix()}")
    return out


def _node_type(folder: Path) -> str | None:
    try:
        return json.loads((folder / "zarr.json").read_text()).get("node_type")
    except (OSError, ValueError):
        return None


@contextlib.contextmanager
def _interrupts_deferred():
    """Hold Ctrl-C (SIGINT) back until the block is done (only the main thread can; elsewhere: no-op)."""
    if threading.current_thread() is not threading.main_thread():
        yield
        return
    caught = []
    previous = signal.signal(signal.SIGINT, lambda signum, frame: caught.append(signum))
    try:
        yield
    finally:
        signal.signal(signal.SIGINT, previous)
        if caught:
            raise KeyboardInterrupt


def swap_in(plan: OutputPlan) -> None:
    """Put the complete replacement in place of the old store and delete the old one.

    Two renames (old -> ``.X.old``, new -> ``X``) and the deletion of ``.X.old``,
    with Ctrl-C held back meanwhile; a process killed between them leaves a
    state :func:`plan_output` completes.  A no-op for a plan that builds in place.
    """
    if not plan.replacing:
        return
    old = trash_path(plan.target)
    with _interrupts_deferred():
        if old.exists():
            shutil.rmtree(old)
        if plan.target.exists():
            plan.target.rename(old)
        plan.build.rename(plan.target)
        plan.swapped = True
        shutil.rmtree(old, ignore_errors=True)


def _command(words) -> str:
    return command_line(list(words))


def interruption_message(plan: OutputPlan | None, words) -> str:
    """The text after ``interrupted`` for a run stopped by Ctrl-C (one line).

    ``words`` is the command as typed, without ``--overwrite`` and ``--resume``
    (``["shera-dask", "run", "cfg.yaml", "--out", "x.zarr"]``).
    """
    words = list(words)
    if plan is not None and plan.action == "create" and not is_store(plan.build):
        return f"nothing was written yet: start it again with `{_command(words)}`"
    if plan is None or not plan.replacing:
        return f"nothing computed is lost: finish it with `{_command(words + ['--resume'])}`"
    if plan.swapped:
        return f"the replacement was complete: {plan.shown} is the new store"
    if plan.build.exists():
        return (f"the old store {plan.shown} is untouched; the unfinished replacement is {plan.shown_build}: "
                f"finish it with `{_command(words + ['--overwrite', '--resume'])}`, or discard it with "
                f"`{_command(['rm', '-r', plan.shown_build])}`")
    return (f"nothing was replaced: the store {plan.shown} is untouched; start again with "
            f"`{_command(words + ['--overwrite'])}`")


def failure_note(plan: OutputPlan | None, words) -> str | None:
    """What to say after a failed replacement (one clause), or None when there is nothing to add."""
    if plan is None or not plan.replacing or plan.swapped or not plan.build.exists():
        return None
    words = list(words)
    return (f"the old store {plan.shown} is untouched; the unfinished replacement is {plan.shown_build}: "
            f"finish it with `{_command(words + ['--overwrite', '--resume'])}`, or discard it with "
            f"`{_command(['rm', '-r', plan.shown_build])}`")

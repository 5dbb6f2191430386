"""Exceptions raised by shera-dask.

Every error the package raises on purpose derives from :class:`SheraError`, so
the command line can print a one-line message instead of a traceback.
"""


class SheraError(Exception):
    """Base class of all deliberate shera-dask errors."""


class InputError(SheraError, ValueError):
    """An input image, PSF or parameter is unusable (NaN pixels, bad sizes, ...)."""


class TooFewGalaxies(InputError):
    """A statistic needs more usable galaxies than it was given (a test that could not run, not a failure)."""


class BandLimitError(SheraError, ValueError):
    """The target PSF has power where the HST PSF has erased the information (paper section 5.2)."""


class ConfigError(SheraError, ValueError):
    """A run configuration is invalid."""


class DataError(SheraError, OSError):
    """A catalogue, FITS file or HDU is missing or malformed."""


def command_line(*words) -> str:
    """A command a message suggests, as one string that works when pasted into a POSIX shell.

    Each word is quoted with :func:`shlex.quote` where it needs it (a path with a
    space or a quote), so ``command_line("shera-dask", "fit", "my dir/run.zarr")``
    is ``shera-dask fit 'my dir/run.zarr'``.  A single list or tuple argument is
    taken as the words.
    """
    import shlex

    if len(words) == 1 and isinstance(words[0], (list, tuple)):
        words = tuple(words[0])
    return shlex.join(str(w) for w in words)

"""Exceptions raised by shera-dask.

Every error the package raises on purpose derives from :class:`SheraError`, so
the command line can print a one-line message instead of a traceback.
"""

import shlex


class SheraError(Exception):
    """Base class of all deliberate shera-dask errors."""


class InputError(SheraError, ValueError):
    """An input image, PSF or parameter is unusable (NaN pixels, bad sizes, ...)."""


class TooFewGalaxies(InputError):
    """A statistic needs more usable galaxies than it was given (a test that could not run, not a failure)."""


class BandLimitError(SheraError, ValueError):
    """The target PSF has power where the HST PSF has erased the information (paper section 5.2)."""


#: ``ConfigError.value`` when the error names no offending value
UNSET = type("_Unset", (), {"__repr__": lambda self: "<unset>"})()


class ConfigError(SheraError, ValueError):
    """A run configuration is invalid.

    Parameters
    ----------
    message : str
        Why the value is wrong (``"must be positive, got -1.0"``); with no ``key``, the whole message.
    key : str, optional
        Dotted path of the offending key (``"noise.variance"``, ``"shears[0]"``).  A section
        checked on its own (:class:`shera_dask.config.NoiseConfig`) gives its local key
        (``"variance"``) and the run configuration qualifies it with :meth:`under`.
    value : object, optional
        The offending value, as data (the message already words it where it is shown).
    text : str, optional
        The section's own wording while the error is unqualified (``"noise.variance: must
        be > 0 ..."`` from :class:`~shera_dask.config.NoiseConfig` used on its own);
        :meth:`under` replaces it by the configuration form.

    Attributes
    ----------
    key, value, message
        As given; ``value`` is :data:`UNSET` when none was.

    Notes
    -----
    ``str(exc)`` is ``text`` when given, else ``config key '<key>': <message>`` for a keyed
    error and ``message`` for an unkeyed one.
    """

    def __init__(self, message: str = "", *, key: str | None = None, value=UNSET, text: str | None = None):
        self.message = str(message)
        self.key = key
        self.value = value
        self._text = text
        super().__init__(str(self))

    def __str__(self) -> str:
        if self._text is not None:
            return self._text
        if self.key is None:
            return self.message
        return f"config key '{self.key}': {self.message}"

    @property
    def has_value(self) -> bool:
        """Whether the error carries the offending value."""
        return self.value is not UNSET

    def under(self, prefix: str) -> "ConfigError":
        """The same error with its key placed under ``prefix``, in the configuration form.

        ``ConfigError("must be > 0", key="variance").under("noise")`` has key
        ``"noise.variance"``; an unkeyed error gets ``prefix`` as its key; a key that is an
        index (``"[0]"``) is appended without a dot.
        """
        if self.key is None:
            key = prefix
        elif self.key.startswith("["):
            key = f"{prefix}{self.key}"
        else:
            key = f"{prefix}.{self.key}"
        new = type(self).__new__(type(self))  # a subclass keeps its class and attributes
        new.__dict__.update(self.__dict__)
        ConfigError.__init__(new, self.message, key=key, value=self.value)
        return new


class DataError(SheraError, OSError):
    """A catalogue, FITS file or HDU is missing or malformed."""


class CatalogMismatch(DataError):
    """The configuration names what the catalogue does not have: a column, a galaxy's PSF stamp, a chip.

    Raised by the checks that need the catalogue (the PSF, WCS and noise sources' ``check``);
    :meth:`shera_dask.config.RunConfig.check_catalog` gives it as the ConfigError of ``key``.

    Parameters
    ----------
    message : str
    key : str
        Dotted path of the configuration key that names it (``"noise.sky"``, ``"target.psf"``).
    """

    def __init__(self, message: str, *, key: str):
        super().__init__(message)
        self.message = str(message)
        self.key = key

    def __str__(self) -> str:
        return self.message


def command_line(*words) -> str:
    """A command a message suggests, as one string that works when pasted into a POSIX shell.

    Each word is quoted with :func:`shlex.quote` where it needs it (a path with a
    space or a quote), so ``command_line("shera-dask", "fit", "my dir/run.zarr")``
    is ``shera-dask fit 'my dir/run.zarr'``.  A single list or tuple argument is
    taken as the words.
    """
    if len(words) == 1 and isinstance(words[0], (list, tuple)):
        words = tuple(words[0])
    return shlex.join(str(w) for w in words)

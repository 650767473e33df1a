"""Error types shared by the whole package.

The CLI maps `InputError` (and its subclasses) to exit code 2 with a one-line message and no
traceback; anything else is an internal error (exit code 1).
"""

from __future__ import annotations


class RpgError(Exception):
    """Base class of every error rpg raises on purpose."""


class InputError(RpgError, ValueError):
    """Bad input from the user: a file, a flag, a folder. Exit code 2, message on one line.

    The message should name the offending file or argument and, where it helps, what was expected.
    """


class WeightsError(InputError):
    """A weights folder is missing a file, or a checkpoint does not match the expected layout."""


class CacheLockedError(InputError):
    """Another rpg process holds the work directory's lock."""

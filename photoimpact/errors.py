"""Errors that the command line reports as bad input (exit status 2, one line)."""

from __future__ import annotations


class InputError(Exception):
    """Bad input: a file, a key or a value that the user must fix.

    The message is one line that names the file and says what is wrong. The
    command line prints it on stderr and exits with status 2, without traceback.
    """


class SceneError(InputError):
    """A scene file that cannot be read or does not validate."""

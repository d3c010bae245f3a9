"""Errors that reach the user.

Every problem with a user's input is raised as :class:`InputError`, which names the file (or
argument) and the problem in one line; the CLI prints that line and exits with status 1.  Anything
else is a bug in hcap and keeps its traceback.
"""

from __future__ import annotations

import os


class HcapError(Exception):
    """Base class of hcap's own errors."""


class InputError(HcapError):
    """Bad input: a file that cannot be read, or data that cannot be right.

    Args:
        source: the file, folder or argument the problem is in (a path or a name such as ``--board``).
        problem: what is wrong, as a short sentence fragment.

    Example:
        >>> str(InputError("rig.json", "missing key 'K'"))
        "rig.json: missing key 'K'"
    """

    def __init__(self, source: str | os.PathLike, problem: str):
        self.source = os.fspath(source)
        self.problem = problem
        super().__init__(f"{self.source}: {problem}")

    def __reduce__(self):
        # Pickled with its two arguments (the message alone would not rebuild it): a worker
        # process's error reaches the caller as itself (hcap.body.depth.SegmentWorker).
        return type(self), (self.source, self.problem)


def user_error_line(exc: BaseException) -> str | None:
    """The one line to print for an error that is the user's input or the machine's (a file that cannot
    be written, a full disk, too little memory), or None for a bug in hcap (whose traceback is kept).

    >>> user_error_line(IsADirectoryError(21, "Is a directory", "out.json"))
    'out.json: Is a directory'
    >>> user_error_line(ZeroDivisionError()) is None
    True
    """
    if isinstance(exc, InputError):
        return str(exc)
    if isinstance(exc, OSError):
        name = exc.filename if exc.filename is not None else None
        what = exc.strerror or str(exc) or type(exc).__name__
        if name is None:
            return what
        extra = f" -> {exc.filename2}" if getattr(exc, "filename2", None) else ""
        return f"{name}{extra}: {what}"
    if isinstance(exc, MemoryError):
        return "out of memory (the input is larger than this machine can hold)"
    return None

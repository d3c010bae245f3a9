"""The outputs of a command, checked before it works and left as found when it fails.

``@writes(files=("out", "plot"), dirs=("overlay",))`` on a handler: before it runs, every given
output is checked writable (:func:`hcap.io.outputs.check_outputs`, naming the flag), and a failure
removes what the run created (:class:`hcap.io.outputs.OutputGuard`).  ``lock``: the attribute of
an output folder that one run at a time may write (:class:`hcap.io.run_dir.RunLock`); ``keep``:
names in it that hold resumable state and survive a failure.
"""

from __future__ import annotations

import functools

from hcap.io.outputs import writing_outputs


def _flag(attr: str) -> str:
    return "--" + attr.replace("_", "-")


def writes(files: tuple[str, ...] = (), dirs: tuple[str, ...] = (), lock: str | None = None, keep: tuple[str, ...] = ()):
    def decorate(handler):
        @functools.wraps(handler)
        def run(args):
            f = {_flag(a): getattr(args, a, None) for a in files}
            d = {_flag(a): getattr(args, a, None) for a in dirs}
            with writing_outputs(f, d, keep=keep, lock=getattr(args, lock, None) if lock else None):
                return handler(args)
        return run
    return decorate

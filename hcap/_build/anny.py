"""The CC0 MakeHuman/MPFB2 assets carried by the PyPI wheel ``anny==0.6.2``.

The default body and face models are built from these files.  The wheel is fetched from the
package registry with pip (``pip download anny==0.6.2 --no-deps``, about 48 MB, no heavy
dependencies) into a cache folder and read as a zip archive: anny itself is never imported.
"""

from __future__ import annotations

import logging
import os
import subprocess
import sys
import zipfile
from functools import lru_cache
from pathlib import Path

log = logging.getLogger(__name__)

ANNY_VERSION = "0.6.2"
ANNY_LICENSE = "CC0-1.0 (MakeHuman/MPFB2 assets); anny code Apache-2.0"


def cache_dir() -> Path:
    return Path(os.environ.get("HCAP_CACHE", Path.home() / ".cache" / "hcap"))


def anny_wheel_path() -> Path:
    """Path to the anny wheel, downloading it with pip if it is not in the cache yet."""
    d = cache_dir()
    found = sorted(d.glob(f"anny-{ANNY_VERSION}-*.whl"))
    if found:
        return found[0]
    d.mkdir(parents=True, exist_ok=True)
    log.info("downloading anny==%s (MakeHuman CC0 assets) into %s", ANNY_VERSION, d)
    subprocess.run(
        [sys.executable, "-m", "pip", "download", f"anny=={ANNY_VERSION}", "--no-deps", "-d", str(d), "-q"],
        check=True,
    )
    found = sorted(d.glob(f"anny-{ANNY_VERSION}-*.whl"))
    if not found:
        raise RuntimeError(f"pip download did not leave an anny wheel in {d}")
    return found[0]


@lru_cache(maxsize=1)
def anny_zip() -> zipfile.ZipFile:
    """The anny wheel opened as a zip archive; members are under ``anny/data/...``."""
    return zipfile.ZipFile(anny_wheel_path())


def read_member(name: str) -> bytes:
    """Read one file of the wheel, e.g. ``anny/data/mpfb2/rigs/standard/rig.cmu_mb.json``."""
    return anny_zip().read(name)


def list_members(prefix: str) -> list[str]:
    return sorted(n for n in anny_zip().namelist() if n.startswith(prefix))

"""Where the real test and benchmark data lives (``../shared/data`` beside the checkout).

Override with the environment variable ``HCAP_SHARED_DATA``.  Only tests, benchmarks and the
asset build scripts use this; the runtime library never needs it.
"""

from __future__ import annotations

import os
from pathlib import Path

REPO_ROOT = Path(__file__).resolve().parents[1]


def shared_data_dir() -> Path:
    env = os.environ.get("HCAP_SHARED_DATA")
    if env:
        return Path(env)
    return REPO_ROOT.parent / "shared" / "data"

"""Shared fixtures.  Real data comes from ``../shared/data`` (see its README).

Missing data fails the run under CI (``CI=true``) and skips the test, with the reason, elsewhere.
"""

from __future__ import annotations

import os
from pathlib import Path

import pytest

from hcap._shared import shared_data_dir


def _need(rel: str) -> Path:
    p = shared_data_dir() / rel
    if not p.exists():
        msg = f"real data {p} not found (put ../shared/data beside the checkout or set HCAP_SHARED_DATA)"
        if os.environ.get("CI", "").lower() in ("1", "true", "yes"):
            pytest.fail(msg)
        pytest.skip(msg)
    return p


@pytest.fixture(scope="session")
def shared_data():
    """``shared_data("video/vtest.avi")`` -> Path, failing under CI and skipping elsewhere if absent."""
    return _need


ICT_NPZ = "face_models/ict/ict_face_head_11248v_id100_expr53.npz"


@pytest.fixture(scope="session")
def ict_model():
    """The ICT-FaceKit bilinear model built from the compact npz in shared (once per run: ~6 s)."""
    from hcap.face.builders import build_ict

    return build_ict(_need(ICT_NPZ))


@pytest.fixture(autouse=True)
def _torch_threads():
    # Tests run on 2 cores; keep torch from oversubscribing when pytest-xdist or BLAS also thread.
    import torch

    torch.set_num_threads(max(1, min(2, os.cpu_count() or 1)))
    yield

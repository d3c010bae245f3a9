"""Fixtures of the body-tracking tests: the default body and prior, a short held-out clip, a frame with an arm out."""

from __future__ import annotations

import pytest

from hcap.body.model import SkinnedBody
from hcap.body.prior import PosePrior
from hcap.synthetic.depth import SynthConfig, synthesize

from ._helpers import HELD_OUT_3DSMAX


@pytest.fixture(scope="package")
def body():
    return SkinnedBody.load("default")


@pytest.fixture(scope="package")
def prior():
    return PosePrior.load("default")


@pytest.fixture(scope="package")
def clip(tmp_path_factory, shared_data):
    """12 frames of a held-out CMU clip rendered at 320x240 by the synth (noise, holes, floor, wall)."""
    bvh = shared_data(HELD_OUT_3DSMAX)
    out = tmp_path_factory.mktemp("clip")
    synthesize(bvh, out, frames=12, config=SynthConfig(size=(320, 240)))
    return out


@pytest.fixture(scope="package")
def arm_out_frame(tmp_path_factory, shared_data):
    """One 320x240 render of the held-out indian_14 with the left arm held out from the body
    (source frame 812: the 18th frame of the 30 fps window from 740 that the tracker lost the arm in)."""
    out = tmp_path_factory.mktemp("arm_out")
    synthesize(shared_data("mocap/cmu_daz/indian_14.bvh"), out, frames=1, config=SynthConfig(size=(320, 240), start=812))
    return out

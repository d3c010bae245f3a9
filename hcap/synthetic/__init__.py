"""Synthetic data with known truth: simulated capture sessions, Kinect-like depth renders, chessboard
views and flash videos, and the demo that captures a simulated session and scores it.

This package is for tests, benchmarks, ``hcap simulate``, ``hcap body synth`` and ``hcap demo``.  The
runtime library never imports it (``tests/test_architecture.py`` checks that), so nothing a user's
capture runs depends on a simulator.

- :mod:`hcap.synthetic.session`: a whole session (face video, Kinect colour + depth, flashes,
  chessboards) and its ``truth.npz``;
- :mod:`hcap.synthetic.depth`: Kinect-like depth of the skinned body playing a BVH clip;
- :mod:`hcap.synthetic.chessboard`: rendered chessboard views of known pose;
- :mod:`hcap.synthetic.flashes`: videos of a flashing scene with a known clock map;
- :mod:`hcap.synthetic.demo`: ``hcap demo`` (simulate, capture, compare with the truth).
"""

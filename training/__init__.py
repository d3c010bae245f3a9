"""Landmark-regressor training (LBF): readers, face boxes, the estimator and ``hcap-train``."""

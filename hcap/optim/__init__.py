"""Numerical optimisation shared by the fits (a small solver a module)."""

from hcap.optim.lm import Damping, Linearization, LMIteration, levenberg_marquardt, lm_iteration

__all__ = ["Damping", "LMIteration", "Linearization", "levenberg_marquardt", "lm_iteration"]

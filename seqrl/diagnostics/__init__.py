"""Diagnostics of return conditioning in stochastic MDPs."""

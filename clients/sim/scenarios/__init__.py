"""Simulator scenarios: pure generators of raw positions and truth (numpy arrays)."""

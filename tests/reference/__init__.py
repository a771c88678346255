"""Recorded outputs that restructures of the core must reproduce."""

"""Tracker simulator: scenarios as pure generators and the kf-sim command."""

"""Experiment configurations (sweep files), the device scripts, and the tools that lay a device call's results into the tree."""

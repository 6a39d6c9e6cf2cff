"""Experiments: grids of runs, run resumably, and their report (python -m experiments)."""

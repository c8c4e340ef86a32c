"""Geometry shared by data, model and evaluation: rotations (one convention), keyposes, trajectories."""

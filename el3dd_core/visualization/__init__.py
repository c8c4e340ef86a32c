"""Visualisation: episodes, point clouds, plans and denoising in Rerun."""

"""Diffusion: noise schedulers (separate from any model) and 3DDA's losses."""

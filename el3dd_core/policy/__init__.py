"""The 3D Diffuser Actor policy (the baseline of EL3DD): configuration, layers, scene encoder, denoiser."""

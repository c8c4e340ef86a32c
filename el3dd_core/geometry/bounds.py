"""Position bounds of relative-to-gripper trajectories, shared by the policy and the trajectory VAE.

Both map these xyz bounds to [-1, 1]; keeping them here lets ``vae`` read them without importing
``policy``, which itself builds the VAE inside latent policies. CALVIN's own bounds are a CALVIN
constant (``el3dd_core.calvin_scene.CALVIN_REL_BOUNDS``).
"""

# CALVIN_REL_BOUNDS to the millimetre: what the desk policies were trained with.
DESK_REL_BOUNDS = ((-0.302, -0.257, -0.216), (0.361, 0.338, 0.184))

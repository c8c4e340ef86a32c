"""Position bounds of relative-to-gripper trajectories, shared by the policy and the trajectory VAE.

Both map these xyz bounds to [-1, 1]; keeping them here lets ``vae`` read them without importing
``policy``, which itself builds the VAE inside latent policies.
"""

# 3DDA's CALVIN bounds for relative-to-gripper xyz: the union of scenes A-D's, widened by 0.01 m
# (3d_diffuser_actor: tasks/calvin_rel_traj_location_bounds_task_ABC_D.json, get_gripper_loc_bounds).
CALVIN_REL_BOUNDS = ((-0.30205888509750367, -0.2568879818916321, -0.21557966828346253),
                     (0.36127854347229005, 0.3377084231376648, 0.18373555898666383))
# The same to the millimetre: what the desk policies were trained with.
DESK_REL_BOUNDS = ((-0.302, -0.257, -0.216), (0.361, 0.338, 0.184))

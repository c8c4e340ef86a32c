"""The trajectory VAE of EL3DD: 19 poses + gripper states <-> a small latent."""

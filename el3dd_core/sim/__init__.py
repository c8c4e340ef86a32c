"""The desk: a CALVIN-compatible pybullet environment built from primitives and the Franka Panda."""

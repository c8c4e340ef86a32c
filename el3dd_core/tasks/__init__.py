"""CALVIN's 34 tasks: symbolic model (chains, initial states), physical oracle, instructions."""

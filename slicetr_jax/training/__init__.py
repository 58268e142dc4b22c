"""Training: the device mesh and shardings, the train state, the jitted steps, checkpoints."""

"""Training: optimiser, train state, jitted steps, checkpoints, logs and the loop."""

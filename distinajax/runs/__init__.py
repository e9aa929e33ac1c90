"""Run folders: the train state, checkpoints (orbax, with digests) and folder I/O."""

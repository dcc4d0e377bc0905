"""Training: the shard datasets, losses, the loop and its checkpoints."""

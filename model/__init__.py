"""The FreeCloth model, pure torch: ``net`` (ops, encoders, decoder, generator, the hybrid model and its config),
``train`` (config, shard datasets, losses, the loop, checkpoints), ``eval`` (splat renderer, metrics, the protocol,
exports). Reaches preprocessing only through ``pipeline.readers`` and the body layer's public helpers."""

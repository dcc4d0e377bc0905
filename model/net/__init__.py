"""The network: pure-torch point ops, PointNet++ encoders, the POP decoder, the folding generator, FreeCloth."""

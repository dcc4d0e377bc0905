"""FreeCloth model: pure-torch point ops, encoders, decoder, generator, losses and their configs.

Layout: `ops` (FPS, ball query, grouping, three-NN interpolation, kNN, Chamfer matching), `encoders` (PointNet++ local
pose encoder, part-aware pose encoder), `decoder` (POP pose decoder), `generator` (SpareNet-style folding generator),
`losses` (Chamfer, normal, regularisers, collision, loss weights), `config` (dataclass configs: `paper` and `tiny`).
"""

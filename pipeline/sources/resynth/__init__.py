"""The ReSynth source: real loaders for POP/FreeCloth files (``assets``, ``frames``, ``cutmap``)."""

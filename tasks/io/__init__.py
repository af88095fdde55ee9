"""Dataset readers: one module per official layout, each returning a ``tasks.sequence.RGBDSequence``."""

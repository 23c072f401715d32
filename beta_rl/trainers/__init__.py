"""Training loops, one per algorithm (``algo.name``)."""

"""Trainer service: online learning of the visual network from Mission Graph batches."""

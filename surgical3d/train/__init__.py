"""Finetuning of the geometry transformer: losses, and (later) the training loop."""

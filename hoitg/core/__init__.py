"""Torch-free helpers that the model side and the service side share."""

"""The errors a request's stages raise (torch-free), in one module that imports nothing of the project, so
that every stage can raise them and ``service/`` can map them to HTTP answers."""
from __future__ import annotations


class InputError(ValueError):
    """Bad input; ``status`` is the HTTP code that says why."""

    def __init__(self, status: int, message: str):
        super().__init__(message)
        self.status = status
        self.message = message


class SegmenterError(ValueError):
    """A segmenter file or its description is unusable."""

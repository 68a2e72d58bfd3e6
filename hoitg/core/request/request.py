"""What a user sends, as one typed request (from a form, a batch row or CLI flags), and the error of a
field that cannot be used."""
from __future__ import annotations

from dataclasses import dataclass, field


class FieldError(ValueError):
    """A request field that cannot be used, with the field's name (``service/`` answers it with a 422)."""

    def __init__(self, field: str, message: str):
        super().__init__(message)
        self.field = field


@dataclass
class Request:
    """What a user sends: the photo's bytes, the object (name or id) and the optional fields."""

    image: bytes
    object: str
    human_mask: bytes | None = None
    object_mask: bytes | None = None
    instances: str | None = None
    bbox: object = None
    object_box: object = None
    keypoints: object = None
    refine: str | None = None
    camera: dict = field(default_factory=dict)
    contact: object = None

"""HOI-TG: single-image 3D human-object interaction reconstruction.

Layout: ``hoitg.core`` (torch-free: geometry, catalog, bundle), ``hoitg.model``
(torch: body models, network, training, export) and ``hoitg.service`` (torch-free:
HTTP service on an ONNX export bundle).
"""
from pathlib import Path

__version__ = "0.1.0"

DATA_DIR = Path(__file__).resolve().parent / "data"

"""The HTTP service and its helpers. Must not import torch or hoitg.model."""

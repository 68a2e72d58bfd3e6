"""The HOI-TG network (hoi_tg.py: the paper's init stage and TG encoder), its ResNet backbones, torch
geometry and the mesh hierarchy (METRO's up-sampling matrices)."""

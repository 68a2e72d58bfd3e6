"""Training data: synthetic scenes (synth.py, appearance.py, procedural_objects.py), the BEHAVE and
InterCap converters (behave.py, annotations.py) and the torch dataset (dataset.py)."""

"""Training (train.py, losses.py), the paper's metrics (evaluate.py) and the bundled segmenter's
training and export (segmenter.py)."""

"""From torch to a bundle: ONNX export and parity (export.py), the official checkpoint's import
(import_official.py), the person model's conversion (build_person.py, tflite_onnx.py) and the
network benchmark (bench.py)."""

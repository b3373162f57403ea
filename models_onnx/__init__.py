"""ONNX models, their manifest, and the torch code that trains and exports them."""

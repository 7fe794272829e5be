"""What the tests share: tiny ONNX graphs built with the onnx package, and scenes on disk."""

"""sixd export: ONNX graphs + bundle manifest."""

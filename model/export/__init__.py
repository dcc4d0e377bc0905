"""Exports of a trained model: the ONNX graph (`model.export.onnx`)."""

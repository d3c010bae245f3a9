"""Export of trained models to ONNX for onnxruntime deployments."""

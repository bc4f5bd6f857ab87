"""The model bundle and the sessions that step it: onnxruntime on CPU or GPU, TensorRT."""

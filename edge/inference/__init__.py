"""The model bundle and the sessions that step it: onnxruntime on CPU or GPU, TensorRT.

What a model can run on, named once here for the configuration, the command line and the
backends (this module imports nothing, so naming them costs no runtime).
"""

MODES = ("cpu", "gpu")
BACKENDS = ("onnxruntime", "tensorrt")
PRECISIONS = ("fp32", "fp16")

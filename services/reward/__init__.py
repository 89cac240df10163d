"""The reward service: ``python -m services.reward`` serves POST /reward and /tracks over the
exported ONNX encoders."""

# syntax=docker/dockerfile:1
# A Ray node for flowdance's Ray Serve application and Ray training runs (deploy/kuberay/rayservice.yaml,
# deploy/ray/serve.yaml), built from the repository root:
#   docker build -f docker/ray.Dockerfile -t flowdance-ray .
# On Ray's own image (what KubeRay expects: ray, bash, the CUDA runtime), the same Ray and Python
# as pyproject.toml's `ray` extra.
ARG RAY_IMAGE=rayproject/ray:2.60.0-py311-gpu
FROM ${RAY_IMAGE}

ENV PYTHONDONTWRITEBYTECODE=1 PYTHONUNBUFFERED=1 PIP_NO_CACHE_DIR=1 PIP_DISABLE_PIP_VERSION_CHECK=1
WORKDIR /home/ray/flowdance

COPY --chown=ray pyproject.toml README.md ./
COPY --chown=ray flowdance_client ./flowdance_client
COPY --chown=ray dance ./dance
COPY --chown=ray services ./services
COPY --chown=ray clients ./clients
RUN pip install '.[ray]' && pip uninstall -y onnxruntime && pip install 'onnxruntime-gpu>=1.18'

ENV FLOWDANCE_MODEL_DIR=/models FLOWDANCE_CACHE_DIR=/tmp/flowdance-cache

# syntax=docker/dockerfile:1
# The reward service (python -m services.reward), built from the repository root:
#   docker build -f docker/reward.Dockerfile .        (docker compose does this)
# The public image. Only tests/e2e/test_docker_compose.py passes another: a local stand-in built by
# docker/e2e/prepare.sh, for machines that reach no image registry.
ARG BASE_IMAGE=python:3.11-slim
FROM ${BASE_IMAGE}

ENV PYTHONDONTWRITEBYTECODE=1 PYTHONUNBUFFERED=1 PIP_NO_CACHE_DIR=1 PIP_DISABLE_PIP_VERSION_CHECK=1
WORKDIR /app

COPY pyproject.toml README.md ./
# The services, the core they run (dance/) and the wire contract (flowdance_client/): no RL clients.
COPY flowdance_client ./flowdance_client
COPY dance ./dance
COPY services ./services
COPY docker ./docker
RUN pip install '.[serve]'

# The reward service runs its encoders on the GPU through onnxruntime's CUDA provider
# (falling back to the CPU without one); build with --build-arg ONNXRUNTIME=onnxruntime for a
# CPU-only image.
ARG ONNXRUNTIME=onnxruntime-gpu
RUN if [ "$ONNXRUNTIME" != "onnxruntime" ]; then pip uninstall -y onnxruntime && pip install "$ONNXRUNTIME>=1.18"; fi

ENV FLOWDANCE_MODEL_DIR=/models FLOWDANCE_CACHE_DIR=/cache
VOLUME ["/models"]
EXPOSE 8000
# Puts a model into an empty /models first (see docker/entrypoint.sh).
ENTRYPOINT ["/app/docker/entrypoint.sh"]
CMD ["python", "-m", "services.reward", "--host", "0.0.0.0", "--port", "8000"]

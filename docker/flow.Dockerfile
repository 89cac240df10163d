# syntax=docker/dockerfile:1
# The flow service (python -m services.flow), built from the repository root:
#   docker build -f docker/flow.Dockerfile .        (docker compose does this)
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

ENV FLOWDANCE_CACHE_DIR=/cache
EXPOSE 8001
CMD ["python", "-m", "services.flow", "--host", "0.0.0.0", "--port", "8001"]

# flowdance services: `docker compose up`, then http://127.0.0.1:8000 (reward) and :8001 (flow).
# Runs on any machine, on the CPU; with an NVIDIA GPU add docker-compose.gpu.yml:
#   docker compose -f docker-compose.yml -f docker-compose.gpu.yml up
# See docker/README.md.

services:
  flow:
    build:
      context: .
      dockerfile: docker/flow.Dockerfile
    command: ["python", "-m", "services.flow", "--host", "0.0.0.0", "--port", "8001"]
    environment:
      FLOWDANCE_FLOW_BACKEND: dis
      FLOWDANCE_API_KEY: ${FLOWDANCE_API_KEY:-}
    ports:
      - "127.0.0.1:8001:8001"
    healthcheck:
      test: ["CMD", "python", "/app/docker/healthcheck.py", "http://127.0.0.1:8001/readyz"]
      interval: 10s
      timeout: 5s
      retries: 3
      start_period: 30s
    restart: unless-stopped

  reward:
    build:
      context: .
      dockerfile: docker/reward.Dockerfile
      # onnxruntime's CPU build; docker-compose.gpu.yml installs onnxruntime-gpu instead.
      args:
        ONNXRUNTIME: onnxruntime
    command: ["python", "-m", "services.reward", "--host", "0.0.0.0", "--port", "8000"]
    environment:
      FLOWDANCE_MODEL_DIR: /models
      FLOWDANCE_FLOW_URL: http://flow:8001
      FLOWDANCE_API_KEY: ${FLOWDANCE_API_KEY:-}
      FLOWDANCE_DEVICE: auto
      FLOWDANCE_BOOTSTRAP: ${FLOWDANCE_BOOTSTRAP:-untrained}
    volumes:
      - models:/models
    ports:
      - "127.0.0.1:8000:8000"
    depends_on:
      flow:
        condition: service_healthy
    healthcheck:
      test: ["CMD", "python", "/app/docker/healthcheck.py", "http://127.0.0.1:8000/readyz"]
      interval: 10s
      timeout: 5s
      retries: 3
      # Covers the first start, when the entrypoint exports (or with FLOWDANCE_BOOTSTRAP=train,
      # trains) a model into the empty volume.
      start_period: 600s
    restart: unless-stopped

volumes:
  models: {}

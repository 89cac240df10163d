# The reward service on one NVIDIA GPU (needs the NVIDIA container toolkit):
#   docker compose -f docker-compose.yml -f docker-compose.gpu.yml up
# docker-compose.yml alone runs on the CPU. The GPU is an override that adds, not one that removes:
# compose cannot drop a key with an override before v2.24 (`!reset`), and Debian's docker-compose
# is v1, so the default must be the file that runs everywhere.
services:
  reward:
    build:
      args:
        ONNXRUNTIME: onnxruntime-gpu
    deploy:
      resources:
        reservations:
          devices:
            - driver: nvidia
              count: 1
              capabilities: [gpu]

# Overlay: give the policy service an NVIDIA GPU (needs the NVIDIA container toolkit).
#   docker compose -f compose.yaml -f compose.gpu.yaml up
services:
  policy:
    environment:
      TOKENSTEER_DEVICE: cuda
    deploy:
      resources:
        reservations:
          devices:
            - driver: nvidia
              count: 1
              capabilities: [gpu]

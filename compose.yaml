# The scale-out layout on one machine: the API (embedded worker off), two simulation workers, Redis.
#
#   docker compose up --build            # http://localhost:8000/ (the page), /docs (the API)
#   docker compose up --scale worker=4   # more workers
#
# On a GPU machine (NVIDIA driver and container toolkit), the `gpu` profile adds an API on port 8001
# and a worker built with VARIANT=cuda, each with one GPU reserved (WORLDDRIVE_DEVICE=cuda):
#
#   docker compose --profile gpu up --build api-gpu worker-gpu redis
name: worlddrive

x-image: &image
  image: worlddrive:${WORLDDRIVE_VARIANT:-cpu}
  build:
    context: .
    args:
      VARIANT: ${WORLDDRIVE_VARIANT:-cpu}

services:
  redis:
    image: redis:7-alpine
    command: ["redis-server", "--appendonly", "yes", "--save", ""]
    volumes: ["redis-data:/data"]
    healthcheck:
      test: ["CMD", "redis-cli", "ping"]
      interval: 5s
      timeout: 3s
      retries: 10

  api:
    <<: *image
    ports: ["8000:8000"]
    environment:
      WORLDDRIVE_QUEUE_URL: redis://redis:6379/0
      WORLDDRIVE_SIMULATION_WORKER: "off"  # the workers below run the jobs
    depends_on:
      redis: {condition: service_healthy}
    stop_grace_period: 30s

  worker:
    <<: *image
    entrypoint: ["worlddrive", "worker"]
    command: ["--queue-url", "redis://redis:6379/0"]
    environment:
      WORLDDRIVE_SIMULATION_MAX_BATCH: "4"
    healthcheck:
      disable: true  # a worker has no HTTP port; the queue's leases detect dead workers
    depends_on:
      redis: {condition: service_healthy}
    stop_grace_period: 40s  # SIGTERM: finish the batch if it fits the drain timeout, else release it
    deploy:
      replicas: 2

  # --- the CUDA variant (profile gpu): /plan in bf16 on the GPU, and a GPU simulation worker ---
  api-gpu:
    image: worlddrive:cuda
    build: &cuda-build
      context: .
      args:
        VARIANT: cuda
    profiles: ["gpu"]
    ports: ["8001:8000"]
    environment:
      WORLDDRIVE_DEVICE: cuda
      WORLDDRIVE_QUEUE_URL: redis://redis:6379/0
      WORLDDRIVE_SIMULATION_WORKER: "off"
      WORLDDRIVE_PLAN_WORKERS: "1"  # one GPU: one inference thread feeds it
    depends_on:
      redis: {condition: service_healthy}
    stop_grace_period: 30s
    deploy:
      resources:
        reservations:
          devices: [{driver: nvidia, count: 1, capabilities: [gpu]}]

  worker-gpu:
    image: worlddrive:cuda
    build: *cuda-build
    profiles: ["gpu"]
    entrypoint: ["worlddrive", "worker"]
    command: ["--queue-url", "redis://redis:6379/0", "--device", "cuda"]
    environment:
      WORLDDRIVE_SIMULATION_MAX_BATCH: "8"
    healthcheck:
      disable: true
    depends_on:
      redis: {condition: service_healthy}
    stop_grace_period: 40s
    deploy:
      resources:
        reservations:
          devices: [{driver: nvidia, count: 1, capabilities: [gpu]}]

volumes:
  redis-data:

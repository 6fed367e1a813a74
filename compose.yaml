# The scale-out layout on one machine: the API (embedded worker off), two simulation workers, Redis.
#
#   docker compose up --build            # http://localhost:8000/ (the page), /docs (the API)
#   docker compose up --scale worker=4   # more workers
#
# On GPU machines build with VARIANT=cuda (WORLDDRIVE_VARIANT=cuda docker compose up --build) and give
# the workers a GPU (uncomment `deploy.resources` below); the API replicas can stay on CPUs or GPUs.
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
      # resources:
      #   reservations:
      #     devices: [{driver: nvidia, count: 1, capabilities: [gpu]}]

volumes:
  redis-data:

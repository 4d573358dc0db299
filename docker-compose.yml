# Tomoseg deployment: Redis, PostgreSQL, the API, a CPU worker and (profile "gpu") a GPU worker,
# sharing one storage volume. Configure through .env (see .env.example).
#   docker compose up -d                 # api + cpu worker
#   docker compose --profile gpu up -d   # plus the GPU worker (NVIDIA container toolkit)
name: tomoseg

x-tomoseg: &tomoseg
  build: .
  image: tomoseg:latest
  env_file:
    - path: .env
      required: false
  environment: &tomoseg-env
    TOMOSEG_DATA_DIR: /data
    TOMOSEG_BROKER_URL: redis://redis:6379/0
    TOMOSEG_DATABASE_URL: postgresql+psycopg://tomoseg:${POSTGRES_PASSWORD:-change-me}@postgres:5432/tomoseg
    HDF5_USE_FILE_LOCKING: "FALSE"
  volumes:
    - storage:/data
  depends_on:
    redis:
      condition: service_healthy
    postgres:
      condition: service_healthy
  restart: unless-stopped

services:
  redis:
    image: redis:7-alpine
    command: ["redis-server", "--appendonly", "yes"]
    volumes:
      - redis:/data
    healthcheck:
      test: ["CMD", "redis-cli", "ping"]
      interval: 5s
      timeout: 3s
      retries: 20
    restart: unless-stopped

  postgres:
    image: postgres:16-alpine
    environment:
      POSTGRES_USER: tomoseg
      POSTGRES_PASSWORD: ${POSTGRES_PASSWORD:-change-me}
      POSTGRES_DB: tomoseg
    volumes:
      - postgres:/var/lib/postgresql/data
    healthcheck:
      test: ["CMD-SHELL", "pg_isready -U tomoseg -d tomoseg"]
      interval: 5s
      timeout: 3s
      retries: 20
    restart: unless-stopped

  api:
    <<: *tomoseg
    command: ["tomoseg", "serve", "--host", "0.0.0.0", "--port", "8000"]
    ports:
      - "${TOMOSEG_PUBLISH_PORT:-8000}:8000"
    healthcheck:
      test: ["CMD", "python", "-c", "import urllib.request; urllib.request.urlopen('http://127.0.0.1:8000/readyz')"]
      interval: 10s
      timeout: 5s
      retries: 10

  worker-cpu:
    <<: *tomoseg
    command: ["tomoseg", "worker", "--queues", "cpu", "--concurrency", "1", "--name", "cpu@%h"]
    healthcheck: &worker-health
      # A worker that stopped consuming (seen after Redis reconnects) fails this and is restarted
      # by the orchestrator (or an autoheal sidecar).
      test: ["CMD-SHELL", "celery -A workers.celery_worker inspect ping -d cpu@$$HOSTNAME --timeout 10"]
      interval: 60s
      timeout: 20s
      retries: 3
    environment:
      <<: *tomoseg-env
      OMP_NUM_THREADS: "4"

  worker-gpu:
    <<: *tomoseg
    profiles: ["gpu"]
    command: ["tomoseg", "worker", "--queues", "gpu", "--concurrency", "1", "--name", "gpu@%h"]
    healthcheck:
      <<: *worker-health
      test: ["CMD-SHELL", "celery -A workers.celery_worker inspect ping -d gpu@$$HOSTNAME --timeout 10"]
    deploy:
      resources:
        reservations:
          devices:
            - driver: nvidia
              count: 1
              capabilities: [gpu]

volumes:
  storage:
  redis:
  postgres:

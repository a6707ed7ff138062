# DREAM, distributed: Postgres + Redis + MinIO, a one-shot migration, the API, one worker
# service per queue family, and beat.
#
#   cp deploy/.env.example .env      # then replace every change-me (see deploy/README.md)
#   docker compose up -d --build
#
# Secrets come only from the environment / an .env file; `:?` makes compose refuse to start
# when one is missing. The GPU pools (reconstruction, render, finetune) reserve NVIDIA GPUs
# and need the NVIDIA Container Toolkit on the host.

x-dream-env: &dream-env
  DREAM_ENV: ${DREAM_ENV:-production}
  DREAM_DATABASE_URL: postgresql+psycopg://dream:${DREAM_POSTGRES_PASSWORD:?set DREAM_POSTGRES_PASSWORD}@postgres:5432/dream
  DREAM_BROKER_URL: redis://:${DREAM_REDIS_PASSWORD:?set DREAM_REDIS_PASSWORD}@redis:6379/0
  DREAM_S3_ENDPOINT: minio:9000
  DREAM_S3_ACCESS_KEY: ${DREAM_S3_ACCESS_KEY:?set DREAM_S3_ACCESS_KEY}
  DREAM_S3_SECRET_KEY: ${DREAM_S3_SECRET_KEY:?set DREAM_S3_SECRET_KEY}
  # Presigned download URLs are signed by the read-only account minio-init creates, never root.
  DREAM_S3_PRESIGN_ACCESS_KEY: ${DREAM_S3_PRESIGN_ACCESS_KEY:?set DREAM_S3_PRESIGN_ACCESS_KEY}
  DREAM_S3_PRESIGN_SECRET_KEY: ${DREAM_S3_PRESIGN_SECRET_KEY:?set DREAM_S3_PRESIGN_SECRET_KEY}
  DREAM_S3_BUCKET: ${DREAM_S3_BUCKET:-dream}
  DREAM_S3_SECURE: "false"
  # Encrypts webhook signing secrets at rest (services/core/secretbox.py).
  DREAM_SECRETS_KEY: ${DREAM_SECRETS_KEY:?set DREAM_SECRETS_KEY}
  DREAM_API_URL: http://api:8000
  DREAM_MIGRATIONS_DIR: /app/migrations

x-app-depends: &app-depends
  migrate:
    condition: service_completed_successfully
  redis:
    condition: service_healthy
  minio-init:
    condition: service_completed_successfully

x-worker: &worker
  build:
    context: .
    dockerfile: deploy/docker/Dockerfile.worker
  image: ${DREAM_IMAGE_PREFIX:-dream}-worker:${DREAM_IMAGE_TAG:-local}
  environment: *dream-env
  depends_on: *app-depends
  restart: unless-stopped
  # Celery's warm shutdown: let running tasks finish (acks are late, so the rest requeue).
  stop_grace_period: 60s

x-worker-gpu: &worker-gpu
  <<: *worker
  build:
    context: .
    dockerfile: deploy/docker/Dockerfile.worker-gpu
  image: ${DREAM_IMAGE_PREFIX:-dream}-worker-gpu:${DREAM_IMAGE_TAG:-local}
  deploy:
    resources:
      reservations:
        devices:
          - driver: nvidia
            count: 1
            capabilities: [gpu]

services:
  postgres:
    image: postgres:15
    environment:
      POSTGRES_USER: dream
      POSTGRES_DB: dream
      POSTGRES_PASSWORD: ${DREAM_POSTGRES_PASSWORD:?set DREAM_POSTGRES_PASSWORD}
    volumes:
      - pgdata:/var/lib/postgresql/data
    command: ["postgres", "-c", "max_connections=200"]
    healthcheck:
      test: ["CMD-SHELL", "pg_isready -U dream -d dream"]
      interval: 5s
      timeout: 5s
      retries: 20
    restart: unless-stopped

  redis:
    image: redis:7
    environment:
      REDISCLI_AUTH: ${DREAM_REDIS_PASSWORD:?set DREAM_REDIS_PASSWORD}
    # The broker: AOF on so queued messages survive a restart.
    command: ["sh", "-c", "exec redis-server --requirepass \"$$REDISCLI_AUTH\" --appendonly yes --save ''"]
    volumes:
      - redisdata:/data
    healthcheck:
      test: ["CMD-SHELL", "redis-cli ping | grep -q PONG"]
      interval: 5s
      timeout: 5s
      retries: 20
    restart: unless-stopped

  # The last MinIO release before the commit deploy/scripts/install-deps.sh builds for the tests
  # (no release tag exists for that commit); the image also carries the `mc` client.
  minio:
    image: minio/minio:${MINIO_IMAGE_TAG:-RELEASE.2025-10-15T17-29-55Z}
    command: ["server", "/data", "--console-address", ":9001"]
    environment:
      MINIO_ROOT_USER: ${DREAM_S3_ACCESS_KEY:?set DREAM_S3_ACCESS_KEY}
      MINIO_ROOT_PASSWORD: ${DREAM_S3_SECRET_KEY:?set DREAM_S3_SECRET_KEY}
    volumes:
      - miniodata:/data
    ports:
      - "127.0.0.1:9001:9001"
    healthcheck:
      test: ["CMD", "mc", "ready", "local"]
      interval: 5s
      timeout: 5s
      retries: 20
    restart: unless-stopped

  # One-shot, idempotent: creates the bucket the app expects (the app does not create it) and
  # the presign account: a MinIO user whose only policy is s3:GetObject on that bucket.
  minio-init:
    image: minio/minio:${MINIO_IMAGE_TAG:-RELEASE.2025-10-15T17-29-55Z}
    depends_on:
      minio:
        condition: service_healthy
    environment:
      S3_ACCESS_KEY: ${DREAM_S3_ACCESS_KEY:?set DREAM_S3_ACCESS_KEY}
      S3_SECRET_KEY: ${DREAM_S3_SECRET_KEY:?set DREAM_S3_SECRET_KEY}
      S3_BUCKET: ${DREAM_S3_BUCKET:-dream}
      PRESIGN_ACCESS_KEY: ${DREAM_S3_PRESIGN_ACCESS_KEY:?set DREAM_S3_PRESIGN_ACCESS_KEY}
      PRESIGN_SECRET_KEY: ${DREAM_S3_PRESIGN_SECRET_KEY:?set DREAM_S3_PRESIGN_SECRET_KEY}
    entrypoint: ["sh", "-ec"]
    command:
      - |
        mc alias set dream http://minio:9000 "$$S3_ACCESS_KEY" "$$S3_SECRET_KEY" >/dev/null
        mc mb --ignore-existing "dream/$$S3_BUCKET"
        printf '{"Version":"2012-10-17","Statement":[{"Effect":"Allow","Action":["s3:GetObject"],"Resource":["arn:aws:s3:::%s/*"]}]}' "$$S3_BUCKET" > /tmp/dream-presign.json
        mc admin policy create dream dream-presign /tmp/dream-presign.json
        mc admin user add dream "$$PRESIGN_ACCESS_KEY" "$$PRESIGN_SECRET_KEY"
        mc admin policy attach dream dream-presign --user "$$PRESIGN_ACCESS_KEY" \
          || mc admin user info dream "$$PRESIGN_ACCESS_KEY" | grep -q dream-presign
    restart: "no"

  # One-shot: Alembic migrations to head before anything else touches the database.
  migrate:
    build:
      context: .
      dockerfile: deploy/docker/Dockerfile.api
    image: ${DREAM_IMAGE_PREFIX:-dream}-api:${DREAM_IMAGE_TAG:-local}
    command: ["dream", "db", "upgrade"]
    environment: *dream-env
    depends_on:
      postgres:
        condition: service_healthy
    restart: "no"

  api:
    build:
      context: .
      dockerfile: deploy/docker/Dockerfile.api
    image: ${DREAM_IMAGE_PREFIX:-dream}-api:${DREAM_IMAGE_TAG:-local}
    command: ["dream", "serve", "--host", "0.0.0.0", "--port", "8000"]
    environment: *dream-env
    depends_on: *app-depends
    ports:
      - "${DREAM_API_PORT:-8000}:8000"
    healthcheck:
      test: ["CMD", "python", "-c", "import urllib.request; urllib.request.urlopen('http://127.0.0.1:8000/healthz', timeout=3)"]
      interval: 10s
      timeout: 5s
      retries: 10
    restart: unless-stopped

  worker-ingest:
    <<: *worker
    command: ["dream", "worker", "--queues", "ingest"]

  worker-reconstruction:
    <<: *worker-gpu
    command: ["dream", "worker", "--queues", "reconstruction"]

  worker-taskspec:
    <<: *worker
    command: ["dream", "worker", "--queues", "taskspec"]

  worker-tamp:
    <<: *worker
    command: ["dream", "worker", "--queues", "tamp"]

  worker-augment:
    <<: *worker
    command: ["dream", "worker", "--queues", "augment"]

  worker-render:
    <<: *worker-gpu
    command: ["dream", "worker", "--queues", "render"]

  worker-assemble:
    <<: *worker
    command: ["dream", "worker", "--queues", "assemble"]

  worker-finetune:
    <<: *worker-gpu
    command: ["dream", "worker", "--queues", "finetune"]

  beat:
    <<: *worker
    command: ["dream", "beat"]
    stop_grace_period: 10s

volumes:
  pgdata:
  redisdata:
  miniodata:

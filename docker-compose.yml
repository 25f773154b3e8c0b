# EFILN with docker compose: the API (several replicas) on a shared PostgreSQL,
# and a trainer under the "train" profile that writes bundles into the shared
# models volume (then: POST /v1/models/reload with an admin key, or SIGHUP).
#
#   cp .env.example .env             # and set real secrets
#   docker compose up -d --scale api=3
#   docker compose --profile train run --rm trainer
#
# The replicas publish host ports 8000-8003 (one each); put a load balancer in
# front for one address. Ingest and admin routes need keys by default.
# Reloads and pinned defaults act on the replica that got the call: after
# `PUT /v1/models/{name}/default` or new bundles, reload them all with
#   docker compose kill -s HUP api
services:
  api:
    build: .
    image: efiln:latest
    env_file: .env
    environment:
      EFILN_DATABASE_URL: postgresql+psycopg://efiln:${POSTGRES_PASSWORD:?set POSTGRES_PASSWORD in .env}@postgres:5432/efiln
      EFILN_MODELS_DIR: /app/models
      EFILN_API_KEYS: ${EFILN_API_KEYS:?set EFILN_API_KEYS in .env}
      EFILN_ADMIN_KEYS: ${EFILN_ADMIN_KEYS:?set EFILN_ADMIN_KEYS in .env}
      EFILN_LOG_LEVEL: info
    ports:
      - "8000-8003:8000"
    volumes:
      - models:/app/models
    depends_on:
      postgres:
        condition: service_healthy
    deploy:
      replicas: 2
    restart: unless-stopped
    stop_grace_period: 35s  # EFILN_SHUTDOWN_TIMEOUT_S (30 s) to drain, and a margin

  postgres:
    image: postgres:16
    environment:
      POSTGRES_USER: efiln
      POSTGRES_DB: efiln
      POSTGRES_PASSWORD: ${POSTGRES_PASSWORD:?set POSTGRES_PASSWORD in .env}
    volumes:
      - pgdata:/var/lib/postgresql/data
    healthcheck:
      test: ["CMD-SHELL", "pg_isready -U efiln -d efiln"]
      interval: 5s
      timeout: 3s
      retries: 10
    restart: unless-stopped

  trainer:
    build:
      context: .
      target: trainer
    image: efiln-trainer:latest
    profiles: ["train"]
    command: ["efiln", "train", "--preset", "cpu", "--out", "/app/models"]
    volumes:
      - models:/app/models

volumes:
  models:
  pgdata:

# EFILN with docker compose: one address (nginx on port 8000) in front of the
# API replicas, which share one PostgreSQL; a trainer under the "train" profile
# writes bundles into the shared models volume.
#
#   cp .env.example .env             # and set real secrets
#   docker compose up -d             # http://localhost:8000: the API and the dashboard;
#                                    # localhost:8001: the v2 inference protocol over gRPC
#   docker compose --profile train run --rm trainer
#   docker compose kill -s HUP api   # every replica rescans the models volume
#
# The API replicas bring the store's schema to their revision at start, under
# a lock, so they migrate once between them (`efiln db upgrade` does the same
# by hand). Ingest and admin routes need keys by default. Reloads and pinned defaults act
# on the replica that got the call: after `PUT /v1/models/{name}/default` or
# new bundles, reload them all with the SIGHUP above.
services:
  proxy:
    image: nginx:1.27
    ports:
      - "8000:8000"
      - "8001:8001"  # gRPC (HTTP/2), to the replicas' EFILN_GRPC_PORT
    volumes:
      # rendered by the image's entrypoint into /etc/nginx/conf.d/
      - ./deploy/nginx/templates:/etc/nginx/templates:ro
    depends_on:
      - api
    restart: unless-stopped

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
    expose:  # reached through the proxy only
      - "8000"
      - "8001"  # gRPC: the image's EFILN_GRPC_PORT
    volumes:
      - models:/app/models
    read_only: true
    tmpfs:  # the only writable paths; /data holds the SQLite store, unused with PostgreSQL
      - /tmp
      - /data
    depends_on:
      # Started beside PostgreSQL, not after its healthcheck: localization is ready without the store, and
      # each replica migrates the schema on its first contact with it (readiness reports it "down" until then).
      postgres:
        condition: service_started
    deploy:
      mode: replicated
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
      interval: 1s
      timeout: 3s
      retries: 30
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
    tmpfs:
      - /data

volumes:
  models:
  pgdata:

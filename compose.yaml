# PostgreSQL, one API and N render workers:
#   BRASS_TOKEN=$(openssl rand -hex 32) docker compose up --build --scale worker=4
#   curl -H "Authorization: Bearer $BRASS_TOKEN" localhost:8000/v1/workers
# (CI builds the image and runs an API and two workers from it: scripts/check-container.)
name: brass

x-brass: &brass
  build: .
  image: brass:latest
  restart: unless-stopped
  depends_on:
    db:
      condition: service_healthy
  environment: &env
    BRASS_DATABASE_URL: postgresql+psycopg://brass:${BRASS_DB_PASSWORD:-brass}@db:5432/brass
    BRASS_TOKEN: ${BRASS_TOKEN:?set BRASS_TOKEN (the API refuses to listen beyond loopback without one)}
    BRASS_LOG_LEVEL: INFO

services:
  db:
    image: postgres:15
    restart: unless-stopped
    environment:
      POSTGRES_USER: brass
      POSTGRES_PASSWORD: ${BRASS_DB_PASSWORD:-brass}
      POSTGRES_DB: brass
    volumes:
      - pgdata:/var/lib/postgresql/data
    healthcheck:
      test: ["CMD-SHELL", "pg_isready -U brass -d brass"]
      interval: 2s
      timeout: 5s
      retries: 30

  api:
    <<: *brass
    command: ["brass", "serve", "--host", "0.0.0.0", "--port", "8000", "--workers", "0"]
    ports:
      - "8000:8000"
    volumes:
      - api-cache:/cache

  worker:
    <<: *brass
    command: ["brass", "worker"]
    deploy:
      replicas: ${BRASS_WORKERS:-2}
    stop_grace_period: 40s   # a worker may finish its job (shutdown_grace 20 s) before it hands it back
    volumes:
      - worker-cache:/cache  # the PoCL kernel cache, shared by the replicas

volumes:
  pgdata:
  api-cache:
  worker-cache:

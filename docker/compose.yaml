# Two replicas sharing one PostgreSQL, behind Envoy, which routes every
# request of a session to the same replica (ring hash on the session header).
# Clients send the session id as gRPC metadata / HTTP header `x-session-id`.
# The replicas require API keys: make the compose secret first, e.g.
#   cargo run --release -- keygen --name fleet --tenant fleet --role writer >> docker/keys.toml
# (the key is printed once on stderr). Then, from the repository root:
#   docker compose -f docker/compose.yaml up --build
name: cylindtrack

secrets:
  keys:
    file: ./keys.toml

x-replica: &replica
  build:
    context: ..
    dockerfile: docker/Dockerfile
  depends_on:
    postgres:
      condition: service_healthy
  restart: unless-stopped
  secrets: [keys]
  environment: &replica-env
    # Reloaded on change: edit docker/keys.toml to add or revoke a key.
    CYLINDTRACK__AUTH__KEYS_FILE: /run/secrets/keys
    CYLINDTRACK__STORE__URL: postgres://postgres@postgres:5432/cylindtrack
    CYLINDTRACK__STORE__LEASE_SECS: "10"
    CYLINDTRACK__STORE__HISTORY: all
  # The binary probes /readyz itself: the image has no curl, and its /bin/sh
  # is dash, which has no /dev/tcp (tools/check_deploy.py runs it to show).
  # Its own 2 s timeout ends before Docker's, so the reason reaches the log.
  healthcheck:
    test: ["CMD", "/usr/local/bin/cylindtrack", "health", "--url", "http://127.0.0.1:8080/readyz", "--timeout", "2"]
    interval: 5s
    timeout: 3s
    retries: 5
  stop_grace_period: 30s

services:
  postgres:
    image: postgres:16-bookworm
    environment:
      POSTGRES_HOST_AUTH_METHOD: trust
      POSTGRES_DB: cylindtrack
    volumes:
      - pgdata:/var/lib/postgresql/data
    healthcheck:
      test: ["CMD", "pg_isready", "-U", "postgres", "-d", "cylindtrack"]
      interval: 2s
      timeout: 2s
      retries: 30

  replica-a:
    <<: *replica
    environment:
      <<: *replica-env
      CYLINDTRACK__STORE__REPLICA_ID: replica-a

  replica-b:
    <<: *replica
    environment:
      <<: *replica-env
      CYLINDTRACK__STORE__REPLICA_ID: replica-b

  envoy:
    image: envoyproxy/envoy:v1.31-latest
    command: ["envoy", "-c", "/etc/envoy/envoy.yaml"]
    volumes:
      - ./envoy.yaml:/etc/envoy/envoy.yaml:ro
    ports:
      - "50051:50051"
      - "8080:8080"
    depends_on:
      - replica-a
      - replica-b

volumes:
  pgdata: {}

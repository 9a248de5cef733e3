# Two replicas sharing one PostgreSQL, behind Envoy, which routes every
# request of a session to the same replica (ring hash on the session header).
# Every answered frame goes to NATS JetStream; two fuser processes
# (`cylindtrack fuse`, docs/fleet-scale.md) share the tenants out and fuse
# each tenant's robots into fleet tracks, published to
# cylindtrack.<tenant>.fleet (their fleet routes on ports 8081 and 8082).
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
    nats:
      condition: service_started
  restart: unless-stopped
  secrets: [keys]
  environment: &replica-env
    # Reloaded on change: edit docker/keys.toml to add or revoke a key.
    CYLINDTRACK__AUTH__KEYS_FILE: /run/secrets/keys
    CYLINDTRACK__STORE__URL: postgres://postgres@postgres:5432/cylindtrack
    CYLINDTRACK__STORE__LEASE_SECS: "10"
    CYLINDTRACK__STORE__HISTORY: all
    CYLINDTRACK__NATS__URL: nats://nats:4222
  # The binary probes /readyz itself: the image has no curl, and its /bin/sh
  # is dash, which has no /dev/tcp (tools/check_deploy.py runs it to show).
  # Its own 2 s timeout ends before Docker's, so the reason reaches the log.
  healthcheck:
    test: ["CMD", "/usr/local/bin/cylindtrack", "health", "--url", "http://127.0.0.1:8080/readyz", "--timeout", "2"]
    interval: 5s
    timeout: 3s
    retries: 5
  stop_grace_period: 30s

x-fuser: &fuser
  <<: *replica
  # The same image; `fuse` instead of `serve`. It needs no database: its
  # leases and checkpoints are in JetStream's key-value buckets.
  entrypoint: ["cylindtrack", "fuse", "--grpc-addr", "0.0.0.0:50053", "--http-addr", "0.0.0.0:8081"]
  depends_on:
    nats:
      condition: service_started
  environment:
    CYLINDTRACK__AUTH__KEYS_FILE: /run/secrets/keys
    CYLINDTRACK__NATS__URL: nats://nats:4222
  healthcheck:
    test: ["CMD", "/usr/local/bin/cylindtrack", "health", "--url", "http://127.0.0.1:8081/readyz", "--timeout", "2"]
    interval: 5s
    timeout: 3s
    retries: 5
  # Long enough for each tenant's last checkpoint and the leases' release.
  stop_grace_period: 15s

services:
  nats:
    image: nats:2.10-alpine
    command: ["-js", "-sd", "/data"]
    volumes:
      - natsdata:/data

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

  fuser-a:
    <<: *fuser
    ports:
      - "8081:8081"

  fuser-b:
    <<: *fuser
    ports:
      - "8082:8081"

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
  natsdata: {}

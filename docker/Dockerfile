# syntax=docker/dockerfile:1
# Multi-stage build of cylindtrack. The build stage runs the README's setup
# step (`make build`, i.e. `cargo build --release`); protoc comes vendored
# with the build dependencies. The ONNX Runtime library for the detector
# comes from the onnxruntime wheel on PyPI (`tools/setup_ort.sh`, which needs
# pip), and the reference detector is copied beside it.
# Build from the repository root:  docker build -f docker/Dockerfile .

FROM rust:1.95-bookworm AS build
WORKDIR /src
COPY . .
RUN apt-get update && apt-get install -y --no-install-recommends python3-pip && rm -rf /var/lib/apt/lists/*
RUN make build
RUN bash tools/setup_ort.sh

FROM debian:bookworm-slim
RUN useradd --system --uid 10001 --home-dir /data cylindtrack \
    && mkdir -p /data && chown cylindtrack /data
COPY --from=build /src/target/release/cylindtrack /usr/local/bin/cylindtrack
COPY --from=build /src/.ort/cpu /opt/cylindtrack/.ort/cpu
COPY --from=build /src/models /opt/cylindtrack/models
# `serve` loads models/reference/ from its working directory by default.
WORKDIR /opt/cylindtrack
ENV ORT_DYLIB_PATH=/opt/cylindtrack/.ort/cpu/libonnxruntime.so.1.31.1
USER cylindtrack
# The embedded SQLite store lives here unless CYLINDTRACK__STORE__URL names
# a PostgreSQL database.
VOLUME ["/data"]
EXPOSE 50051 8080
ENV CYLINDTRACK__LOG__JSON=true
ENTRYPOINT ["cylindtrack", "serve", "--grpc-addr", "0.0.0.0:50051", "--http-addr", "0.0.0.0:8080", "--data-dir", "/data"]

# syntax=docker/dockerfile:1.7
# The Swarm-ReID image: the daemon and the harness. Build from the repository root:
#   docker build -f deploy/Dockerfile -t swarm-reid .
#
# Stage 1 caches the dependency build: only the manifests are copied first, with stub sources,
# so that a change to our code does not rebuild zenoh and friends (~6 minutes).
FROM rust:1.95-slim-bookworm AS deps
WORKDIR /src
COPY Cargo.toml Cargo.lock ./
COPY core/Cargo.toml core/
COPY proto/Cargo.toml proto/
COPY daemon/Cargo.toml daemon/
COPY sim-harness/Cargo.toml sim-harness/
COPY tests/Cargo.toml tests/
RUN for c in core proto daemon sim-harness; do mkdir -p $c/src && echo 'fn main() {}' > $c/src/main.rs \
      && touch $c/src/lib.rs; done \
    && mkdir -p core/benches daemon/benches && echo 'fn main() {}' > core/benches/core.rs \
    && echo 'fn main() {}' > daemon/benches/perception.rs \
    && touch tests/support.rs tests/sockets.rs tests/faults.rs tests/security.rs tests/deploy.rs tests/perception.rs
RUN --mount=type=cache,target=/usr/local/cargo/registry \
    cargo build --release --locked -p swarm-reid-daemon -p swarm-reid-sim || true

# Stage 2: our code on top of the cached dependencies.
FROM deps AS build
COPY . .
RUN --mount=type=cache,target=/usr/local/cargo/registry \
    touch core/src/lib.rs proto/src/lib.rs daemon/src/lib.rs sim-harness/src/lib.rs \
    && cargo build --release --locked -p swarm-reid-daemon -p swarm-reid-sim

# Stage 3: the ONNX Runtime library from its wheel (the daemon loads it at run time).
FROM python:3.11-slim-bookworm AS onnxruntime
RUN pip download --no-deps --only-binary=:all: onnxruntime==1.32.0 -d /wheel \
    && python -m zipfile -e /wheel/onnxruntime-*.whl /ort \
    && cp /ort/onnxruntime/capi/libonnxruntime.so.1.32.0 /libonnxruntime.so

# Stage 4: the slim runtime image.
FROM debian:bookworm-slim
RUN apt-get update && apt-get install -y --no-install-recommends ca-certificates curl \
    && rm -rf /var/lib/apt/lists/* \
    && useradd --system --uid 10001 --home-dir /var/lib/swarm-reid --create-home swarm
COPY --from=build /src/target/release/swarm-reid-daemon /src/target/release/swarm-sim /usr/local/bin/
COPY --from=onnxruntime /libonnxruntime.so /usr/local/lib/libonnxruntime.so
COPY deploy/robot.toml /etc/swarm-reid/robot.toml
# Camera sources need models too: mount a models/fetch.py cache and point
# SWARM_REID_PERCEPTION__DETECTOR__MODEL / __EMBEDDER__MODEL at it (deploy/robot-camera.toml).
ENV SWARM_REID_PERCEPTION__ONNX_RUNTIME=/usr/local/lib/libonnxruntime.so \
    SWARM_REID_SNAPSHOT_DIR=/var/lib/swarm-reid \
    SWARM_REID_METRICS_LISTEN=0.0.0.0:9464
USER swarm
VOLUME /var/lib/swarm-reid
EXPOSE 7447 9464
HEALTHCHECK --interval=10s --timeout=3s --start-period=20s --retries=3 \
    CMD curl -fsS http://127.0.0.1:9464/healthz || exit 1
ENTRYPOINT ["swarm-reid-daemon"]
CMD ["--config", "/etc/swarm-reid/robot.toml"]

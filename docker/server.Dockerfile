# lmap-server image (multi-stage). Build from the repository root:
#
#   docker build -f docker/server.Dockerfile -t lmap-server .                  # compiles in rust:bookworm
#   docker/build.sh                                                            # here: buildah, host binary
#
# Where the binary comes from (build argument BINARY_FROM):
#   build     (default) the `build` stage: the Rust builder image RUST_IMAGE, Debian's protoc, and the
#             pinned CPU libtorch 2.13.0 cut from the hash-pinned PyPI torch wheel by
#             scripts/install_libtorch.sh (the same command as scripts/setup.sh), then
#             `cargo build --release --locked -p lmap-server`.
#   prebuilt  the `prebuilt` stage: copies docker/.prebuilt/{bin,lib} that docker/build.sh fills from a
#             host build (target/release/lmap-server + .deps/libtorch/lib). Used where no Rust builder
#             image can be pulled; the host is Debian 12 too, so the binary's glibc/libstdc++ match the
#             runtime base.
# Only the stage that BINARY_FROM names is built (BuildKit and buildah both skip unused stages).
#
# The runtime stage: debian:bookworm-slim + libtorch's four CPU libraries (no headers, no toolchain),
# the stripped server binary, Debian's python3-grpcio for the grpc.health.v1 HEALTHCHECK
# (docker/healthcheck.py), a non-root user (uid 10001). The checkpoint is not baked in: mount it at
# /models/default (compose and Kubernetes do), or set LMAP_CHECKPOINT.
ARG RUST_IMAGE=rust:1.95-bookworm
ARG BASE_IMAGE=debian:bookworm-slim
ARG BINARY_FROM=build

# ---------------------------------------------------------------------------------------- build stage
FROM ${RUST_IMAGE} AS build
RUN apt-get update \
 && DEBIAN_FRONTEND=noninteractive apt-get install -y --no-install-recommends \
      protobuf-compiler libhdf5-dev pkg-config python3-pip ca-certificates binutils \
 && rm -rf /var/lib/apt/lists/*
WORKDIR /src
# libtorch first: its ~540 MB download is cached as long as the script does not change.
COPY scripts/install_libtorch.sh scripts/install_libtorch.sh
RUN bash scripts/install_libtorch.sh /src/.deps/libtorch
COPY Cargo.toml Cargo.lock ./
COPY .cargo .cargo
COPY proto proto
COPY models models
COPY server server
RUN cargo build --release --locked -p lmap-server --bin lmap-server \
 && mkdir -p /out/bin /out/lib \
 && cp target/release/lmap-server /out/bin/ \
 && strip --strip-debug /out/bin/lmap-server \
 && cp -L .deps/libtorch/lib/*.so* /out/lib/ \
 && cp .deps/libtorch/build-version /out/lib/libtorch-build-version

# ------------------------------------------------------------------------------------- prebuilt stage
FROM scratch AS prebuilt
COPY docker/.prebuilt/ /out/

# -------------------------------------------------------------------------------------- binary chosen
FROM ${BINARY_FROM} AS binary

# ------------------------------------------------------------------------------------------- runtime
FROM ${BASE_IMAGE} AS runtime
RUN apt-get update \
 && DEBIAN_FRONTEND=noninteractive apt-get install -y --no-install-recommends python3-minimal python3-grpcio \
 && rm -rf /var/lib/apt/lists/* /var/cache/apt/*.bin /usr/share/doc/* /usr/share/man/* \
 && groupadd --system --gid 10001 lmap \
 && useradd --system --uid 10001 --gid 10001 --no-create-home --home-dir /nonexistent \
      --shell /usr/sbin/nologin lmap \
 && mkdir -p /models
COPY --from=binary /out/lib/ /opt/libtorch/lib/
COPY --from=binary /out/bin/lmap-server /usr/local/bin/lmap-server
COPY docker/healthcheck.py /usr/local/bin/lmap-healthcheck
RUN chmod 0755 /usr/local/bin/lmap-healthcheck /usr/local/bin/lmap-server \
 && LD_LIBRARY_PATH=/opt/libtorch/lib /usr/local/bin/lmap-server --version
# The binary's rpath names the build tree; the libraries live here instead.
ENV LD_LIBRARY_PATH=/opt/libtorch/lib \
    LMAP_CHECKPOINT=/models/default \
    LMAP_LISTEN=0.0.0.0:50051 \
    LMAP_METRICS_LISTEN=0.0.0.0:9090 \
    LMAP_LOG_FORMAT=json \
    LMAP_DRAIN_TIMEOUT_S=30
USER 10001:10001
EXPOSE 50051 9090
STOPSIGNAL SIGTERM
# SERVING only after warm-up; NOT_SERVING while draining after SIGTERM.
HEALTHCHECK --interval=10s --timeout=5s --start-period=120s --retries=3 \
  CMD ["/usr/local/bin/lmap-healthcheck", "--quiet"]
ENTRYPOINT ["/usr/local/bin/lmap-server"]

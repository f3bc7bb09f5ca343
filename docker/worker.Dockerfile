# Python evaluation worker: lmap_client (planner client, environments, the evaluation farm) and the
# grpc.health.v1 probe. Build from the repository root:
#
#   docker build -f docker/worker.Dockerfile -t lmap-worker .
#   docker/build.sh --worker            # here, with buildah (needs PyPI, about 5 minutes)
#
# Default command: the farm's CLI (`python -m lmap_client.evaluate --help`). compose.yaml waits for the
# servers with `lmap-healthcheck --wait` and then runs the farm against them.
ARG BASE_IMAGE=debian:bookworm-slim
FROM ${BASE_IMAGE}
RUN apt-get update \
 && DEBIAN_FRONTEND=noninteractive apt-get install -y --no-install-recommends python3 python3-venv ca-certificates \
 && rm -rf /var/lib/apt/lists/* /var/cache/apt/*.bin /usr/share/doc/* /usr/share/man/* \
 && groupadd --system --gid 10001 lmap \
 && useradd --system --uid 10001 --gid 10001 --create-home --home-dir /home/lmap --shell /usr/sbin/nologin lmap
ENV VIRTUAL_ENV=/opt/venv PATH=/opt/venv/bin:/usr/local/sbin:/usr/local/bin:/usr/sbin:/usr/bin:/sbin:/bin \
    PYTHONDONTWRITEBYTECODE=1 PIP_NO_CACHE_DIR=1 PIP_DISABLE_PIP_VERSION_CHECK=1
RUN python3 -m venv /opt/venv
# The package ships its generated gRPC stubs (lmap_client/proto), so the .proto is not needed here.
COPY client-py /src/client-py
RUN pip install /src/client-py grpcio-health-checking==1.86.0 \
 && rm -rf /src/client-py/build
COPY docker/healthcheck.py /usr/local/bin/lmap-healthcheck
COPY docker/replicas.py /usr/local/bin/lmap-replicas
RUN chmod 0755 /usr/local/bin/lmap-healthcheck /usr/local/bin/lmap-replicas \
 && python -c "import lmap_client, lmap_client.farm, grpc_health.v1.health_pb2"
USER 10001:10001
WORKDIR /home/lmap
ENTRYPOINT ["python", "-m", "lmap_client.evaluate"]
CMD ["--help"]

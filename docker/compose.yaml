# The lmap stack: two planner replicas, Prometheus (scrape + alert rules), Grafana (provisioned
# dashboard) and an evaluation-farm worker that hashes episodes over both replicas.
#
#   docker compose -f docker/compose.yaml up --build
#   Grafana http://127.0.0.1:3000 (anonymous viewer; dashboard "lmap planning server"),
#   Prometheus http://127.0.0.1:9091, planner 127.0.0.1:50051 / :50052, results in docker/.results/.
#
# LMAP_MODEL_DIR: checkpoint directory served (default models/zoo/hopper-mod); LMAP_ENV: the farm's
# environment (default lmap/HopperModNoise-v0, which hopper-mod was trained for); LMAP_EPISODES.
name: lmap

x-server: &server
  build:
    context: ..
    dockerfile: docker/server.Dockerfile
  image: lmap-server:latest
  volumes:
    - ${LMAP_MODEL_DIR:-../models/zoo/hopper-mod}:/models/default:ro
  environment:
    LMAP_LISTEN: 0.0.0.0:50051
    LMAP_METRICS_LISTEN: 0.0.0.0:9090
    LMAP_LOG_FORMAT: json
    LMAP_MAX_BUDGET_MS: "10000"
    LMAP_DRAIN_TIMEOUT_S: "20"
  # The image's HEALTHCHECK (grpc.health.v1 through lmap-healthcheck) decides "healthy".
  healthcheck:
    test: ["CMD", "/usr/local/bin/lmap-healthcheck", "--quiet"]
    interval: 10s
    timeout: 5s
    start_period: 120s
    retries: 3
  # SIGTERM: health NOT_SERVING, in-flight Acts finish (drain 20 s > the 10 s longest budget).
  stop_signal: SIGTERM
  stop_grace_period: 30s
  restart: unless-stopped

services:
  server-1:
    <<: *server
    ports: ["127.0.0.1:50051:50051", "127.0.0.1:9101:9090"]
  server-2:
    <<: *server
    ports: ["127.0.0.1:50052:50051", "127.0.0.1:9102:9090"]

  prometheus:
    image: prom/prometheus:v2.53.4
    command:
      - --config.file=/etc/prometheus/prometheus.yml
      - --storage.tsdb.retention.time=7d
    volumes:
      - ./prometheus:/etc/prometheus:ro
    ports: ["127.0.0.1:9091:9090"]
    depends_on: [server-1, server-2]

  grafana:
    image: grafana/grafana:11.6.0
    environment:
      GF_AUTH_ANONYMOUS_ENABLED: "true"
      GF_AUTH_ANONYMOUS_ORG_ROLE: Viewer
      GF_DASHBOARDS_DEFAULT_HOME_DASHBOARD_PATH: /var/lib/grafana/dashboards/lmap.json
    volumes:
      - ./grafana/provisioning:/etc/grafana/provisioning:ro
      - ./grafana/dashboards:/var/lib/grafana/dashboards:ro
    ports: ["127.0.0.1:3000:3000"]
    depends_on: [prometheus]

  worker:
    build:
      context: ..
      dockerfile: docker/worker.Dockerfile
    image: lmap-worker:latest
    depends_on:
      server-1: {condition: service_healthy}
      server-2: {condition: service_healthy}
    volumes:
      - ./.results:/results
    entrypoint: ["/bin/sh", "-c"]
    command:
      - >-
        lmap-healthcheck --wait 300 server-1:50051 server-2:50051 &&
        python -m lmap_client.evaluate --env "$${LMAP_ENV:-lmap/HopperModNoise-v0}" --policy lmap
        --server server-1:50051,server-2:50051 --episodes "$${LMAP_EPISODES:-20}" --workers 2
        --budget-ms 50 --out /results/farm --no-progress
    environment:
      LMAP_ENV: ${LMAP_ENV:-lmap/HopperModNoise-v0}
      LMAP_EPISODES: ${LMAP_EPISODES:-20}
    restart: "no"

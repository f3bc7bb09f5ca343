# Prometheus for the compose stack (docker/compose.yaml): scrapes every lmap-server replica's
# /metrics (port 9090 inside the container) and evaluates docker/prometheus/alerts.yml.
# Kubernetes: docker/k8s/prometheus-scrape.yaml has the pod-discovery job instead.
global:
  scrape_interval: 5s
  evaluation_interval: 15s
rule_files:
  - alerts.yml   # relative to this file (compose mounts docker/prometheus at /etc/prometheus)
scrape_configs:
  - job_name: lmap
    metrics_path: /metrics
    static_configs:
      - targets: ["server-1:9090", "server-2:9090"]
        labels:
          service: lmap-server

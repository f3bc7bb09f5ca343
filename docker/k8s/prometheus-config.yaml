# Prometheus scrape job for the lmap pods (kubernetes_sd, the pods' prometheus.io/* annotations). The
# alert rules (docker/prometheus/alerts.yml) go beside it in a second ConfigMap mounted in the same
# directory:
#   kubectl create configmap lmap-prometheus-rules -n lmap --from-file=docker/prometheus/alerts.yml
apiVersion: v1
kind: ConfigMap
metadata:
  name: lmap-prometheus
  namespace: lmap
data:
  prometheus.yml: |
    global:
      scrape_interval: 10s
      evaluation_interval: 30s
    rule_files:
      - alerts.yml
    scrape_configs:
      - job_name: lmap
        kubernetes_sd_configs:
          - role: pod
            namespaces: {names: [lmap]}
        relabel_configs:
          - source_labels: [__meta_kubernetes_pod_label_app_kubernetes_io_name]
            regex: lmap-server
            action: keep
          - source_labels: [__meta_kubernetes_pod_annotation_prometheus_io_scrape]
            regex: "true"
            action: keep
          - source_labels: [__address__, __meta_kubernetes_pod_annotation_prometheus_io_port]
            regex: ([^:]+)(?::\d+)?;(\d+)
            replacement: $1:$2
            target_label: __address__
          - source_labels: [__meta_kubernetes_pod_name]
            target_label: pod
          - source_labels: [__meta_kubernetes_namespace]
            target_label: namespace

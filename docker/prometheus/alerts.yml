# Alerting rules for lmap-server (`promtool check rules docker/prometheus/alerts.yml`; the metric names
# are checked against a live server by tests/test_deploy_prometheus.py).
#
# The session and node limits come from the server's own gauges (lmap_sessions_max,
# lmap_tree_nodes_max). One constant mirrors a client setting (keep in sync):
#   0.100      default budget_ms = 100 (--default-budget-ms); use the budget your workers send
groups:
  - name: lmap-server
    rules:
      # Share of Acts whose hard deadline was missed (best-so-far cut, answered late, or no decision).
      - alert: LmapDeadlineOverrunRateHigh
        expr: |
          sum by (instance) (rate(lmap_deadline_overruns_total[5m]))
            / clamp_min(sum by (instance) (rate(lmap_act_duration_seconds_count[5m])), 1e-9)
            > 0.01
        for: 10m
        labels: {severity: warning}
        annotations:
          summary: "{{ $labels.instance }}: {{ $value | humanizePercentage }} of Acts overran their deadline"
          description: "lmap_deadline_overruns_total by outcome tells cut / late / no_decision apart. Overload (queue time) or a budget below the model's forward time."
      # Any deadline overrun that produced no decision at all (the client got DEADLINE_EXCEEDED).
      - alert: LmapNoDecisionOverruns
        expr: sum by (instance) (rate(lmap_deadline_overruns_total{outcome="no_decision"}[5m])) > 0
        for: 5m
        labels: {severity: warning}
        annotations:
          summary: "{{ $labels.instance }}: Acts end in DEADLINE_EXCEEDED"
      # p99 of the handler-side Act latency over the per-decision budget.
      - alert: LmapActLatencyP99OverBudget
        expr: |
          histogram_quantile(0.99, sum by (instance, le) (rate(lmap_act_duration_seconds_bucket{outcome="ok"}[5m])))
            > 0.100
        for: 10m
        labels: {severity: warning}
        annotations:
          summary: "{{ $labels.instance }}: Act p99 {{ $value | humanizeDuration }} is over the 100 ms budget"
      # Budget-independent variant: more than 1% of answers came after their hard deadline.
      - alert: LmapAnswersAfterDeadline
        expr: histogram_quantile(0.01, sum by (instance, le) (rate(lmap_budget_slack_seconds_bucket[5m]))) < 0
        for: 10m
        labels: {severity: warning}
        annotations:
          summary: "{{ $labels.instance }}: the 1st percentile of budget slack is negative (late answers)"
      - alert: LmapSessionTableNearFull
        expr: max by (instance) (lmap_sessions_active / lmap_sessions_max) > 0.9
        for: 5m
        labels: {severity: warning}
        annotations:
          summary: "{{ $labels.instance }}: open episodes at {{ $value | humanizePercentage }} of --max-sessions"
          description: "StartEpisode fails with RESOURCE_EXHAUSTED when full. Scale out (the client hashes episodes over the headless Service's replicas) or end episodes."
      - alert: LmapTreeNodesNearLimit
        expr: |
          max by (instance) (lmap_tree_nodes_total / lmap_tree_nodes_max) > 0.9
            or sum by (instance) (rate(lmap_sessions_closed_total{reason="evicted"}[10m])) > 0
        for: 5m
        labels: {severity: warning}
        annotations:
          summary: "{{ $labels.instance }}: search trees near --global-max-nodes (idle episodes are being evicted)"
      # The planner executor is not healthy: the replica is down, the planner loop restarted, a search
      # or forward pass panicked, or the model fails. (lmap_ready mirrors grpc.health.v1, which the
      # Kubernetes probes use.)
      - alert: LmapExecutorNotReady
        expr: |
          up{job=~"lmap.*"} == 0
            or lmap_ready == 0
            or increase(lmap_executor_restarts_total[10m]) > 0
            or increase(lmap_panics_total[10m]) > 0
            or sum by (instance, job) (increase(lmap_model_errors_total[10m])) > 0
        for: 1m
        labels: {severity: critical}
        annotations:
          summary: "{{ $labels.instance }}: lmap executor not ready (down, restarted, panicked or model errors)"
      # A new version in the model repository could not be loaded or warmed up: the old version
      # goes on serving, and the new one is not tried again until its manifest changes.
      - alert: LmapModelVersionRefused
        expr: increase(lmap_model_loads_total{outcome="refused"}[15m]) > 0
        labels: {severity: warning}
        annotations:
          summary: "{{ $labels.instance }}: a new version of model {{ $labels.model }} was refused (see the server log)"
      # Acts arrive but no decisions come out.
      - alert: LmapExecutorStalled
        expr: |
          sum by (instance) (rate(lmap_act_duration_seconds_count[5m])) > 0
            unless sum by (instance) (rate(lmap_decisions_total[5m])) > 0
        for: 5m
        labels: {severity: critical}
        annotations:
          summary: "{{ $labels.instance }}: Acts arrive but the planner delivers no decisions"
      - alert: LmapErrorRateHigh
        expr: |
          sum by (instance) (rate(lmap_requests_total{code!~"OK|NOT_FOUND|CANCELLED"}[5m]))
            / clamp_min(sum by (instance) (rate(lmap_requests_total[5m])), 1e-9) > 0.05
        for: 10m
        labels: {severity: warning}
        annotations:
          summary: "{{ $labels.instance }}: {{ $value | humanizePercentage }} of calls fail"

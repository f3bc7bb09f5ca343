apiVersion: 1
providers:
  - name: lmap
    folder: lmap
    type: file
    disableDeletion: true
    allowUiUpdates: false
    options:
      path: /var/lib/grafana/dashboards

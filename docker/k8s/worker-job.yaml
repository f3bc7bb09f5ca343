# One evaluation-farm run against the replicas behind the headless Service.
apiVersion: batch/v1
kind: Job
metadata:
  name: lmap-eval
  namespace: lmap
spec:
  backoffLimit: 0
  ttlSecondsAfterFinished: 86400
  template:
    metadata:
      labels: {app.kubernetes.io/name: lmap-worker}
    spec:
      restartPolicy: Never
      securityContext:
        runAsNonRoot: true
        runAsUser: 10001
        runAsGroup: 10001
        seccompProfile: {type: RuntimeDefault}
      containers:
        - name: worker
          image: registry.example.com/lmap/lmap-worker:0.1.0
          command: ["/bin/sh", "-c"]
          args:
            - >-
              SERVERS=$(lmap-replicas lmap-server-headless.lmap.svc.cluster.local:50051) &&
              lmap-healthcheck --wait 300 "$SERVERS" &&
              python -m lmap_client.evaluate --env lmap/HopperModNoise-v0 --policy lmap --server "$SERVERS"
              --episodes 100 --workers 8 --budget-ms 50 --out /results/hopper-lmap --no-progress
          resources:
            requests: {cpu: "8", memory: 4Gi}
            limits: {memory: 8Gi}
          securityContext:
            allowPrivilegeEscalation: false
            capabilities: {drop: ["ALL"]}
          volumeMounts:
            - {name: results, mountPath: /results}
      volumes:
        - name: results
          emptyDir: {}

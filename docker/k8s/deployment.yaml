# lmap-server replicas. Readiness/liveness/startup are native gRPC probes on grpc.health.v1 (Kubernetes
# >= 1.27): readiness asks about lmap.v1.Planner (SERVING after warm-up, NOT_SERVING from SIGTERM on),
# liveness about the whole server ("").
#
# Termination, step by step (the numbers must keep this order):
#   preStop sleep 5 s        the pod is already out of the headless Service's DNS answers and endpoints;
#   SIGTERM                  health NOT_SERVING, no new calls accepted, in-flight Acts finish;
#   LMAP_DRAIN_TIMEOUT_S 20  > the longest budget (LMAP_MAX_BUDGET_MS 10000 = 10 s);
#   terminationGracePeriodSeconds 45 > 5 + 20, with margin, before SIGKILL.
# Open episodes (warm trees) do not move: they end with the pod (clients see NOT_FOUND and restart).
apiVersion: apps/v1
kind: Deployment
metadata:
  name: lmap-server
  namespace: lmap
  labels: {app.kubernetes.io/name: lmap-server, app.kubernetes.io/component: planner}
spec:
  replicas: 2
  revisionHistoryLimit: 5
  selector:
    matchLabels: {app.kubernetes.io/name: lmap-server}
  strategy:
    type: RollingUpdate
    rollingUpdate: {maxSurge: 1, maxUnavailable: 0}
  template:
    metadata:
      labels: {app.kubernetes.io/name: lmap-server, app.kubernetes.io/component: planner}
      annotations:
        prometheus.io/scrape: "true"
        prometheus.io/port: "9090"
        prometheus.io/path: /metrics
    spec:
      terminationGracePeriodSeconds: 45
      enableServiceLinks: false
      securityContext:
        runAsNonRoot: true
        runAsUser: 10001
        runAsGroup: 10001
        fsGroup: 10001
        seccompProfile: {type: RuntimeDefault}
      affinity:
        podAntiAffinity:
          preferredDuringSchedulingIgnoredDuringExecution:
            - weight: 100
              podAffinityTerm:
                topologyKey: kubernetes.io/hostname
                labelSelector:
                  matchLabels: {app.kubernetes.io/name: lmap-server}
      containers:
        - name: lmap-server
          image: registry.example.com/lmap/lmap-server:0.1.0
          imagePullPolicy: IfNotPresent
          ports:
            - {name: grpc, containerPort: 50051, protocol: TCP}
            - {name: metrics, containerPort: 9090, protocol: TCP}
          env:
            - {name: LMAP_CHECKPOINT, value: /models/hopper-mod}
            - {name: LMAP_LISTEN, value: "0.0.0.0:50051"}
            - {name: LMAP_METRICS_LISTEN, value: "0.0.0.0:9090"}
            - {name: LMAP_LOG_FORMAT, value: json}
            - {name: LMAP_DEFAULT_BUDGET_MS, value: "100"}
            - {name: LMAP_MAX_BUDGET_MS, value: "10000"}
            - {name: LMAP_DRAIN_TIMEOUT_S, value: "20"}
            - {name: LMAP_MAX_SESSIONS, value: "1024"}
          resources:
            # Planning is CPU-bound (libtorch inference + tree search). No CPU limit: CFS throttling
            # would turn into deadline overruns; the request is what the scheduler reserves.
            requests: {cpu: "2", memory: 2Gi}
            limits: {memory: 6Gi}
          startupProbe:
            grpc: {port: 50051, service: lmap.v1.Planner}
            periodSeconds: 5
            failureThreshold: 60   # up to 5 minutes of checkpoint loading and warm-up
          readinessProbe:
            grpc: {port: 50051, service: lmap.v1.Planner}
            periodSeconds: 5
            timeoutSeconds: 2
            failureThreshold: 1
            successThreshold: 1
          livenessProbe:
            grpc: {port: 50051}
            periodSeconds: 10
            timeoutSeconds: 5
            failureThreshold: 6
          lifecycle:
            preStop:
              exec: {command: ["/bin/sleep", "5"]}
          securityContext:
            allowPrivilegeEscalation: false
            readOnlyRootFilesystem: true
            capabilities: {drop: ["ALL"]}
          volumeMounts:
            - {name: models, mountPath: /models, readOnly: true}
            - {name: tmp, mountPath: /tmp}
      volumes:
        # The checkpoints (models/zoo/<name> directories). Any read-only volume will do: a PVC filled
        # once, an image volume, or a derived image that COPYs the checkpoint to /models.
        - name: models
          persistentVolumeClaim: {claimName: lmap-models, readOnly: true}
        - name: tmp
          emptyDir: {sizeLimit: 256Mi}

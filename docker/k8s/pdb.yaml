# Voluntary disruptions (node drains) take one replica at a time.
apiVersion: policy/v1
kind: PodDisruptionBudget
metadata:
  name: lmap-server
  namespace: lmap
spec:
  maxUnavailable: 1
  selector:
    matchLabels: {app.kubernetes.io/name: lmap-server}

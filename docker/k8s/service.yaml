# Headless: DNS returns one record per ready pod (not-ready and draining pods drop out), so clients
# hash episodes over the replicas themselves (lmap_client.routing; the worker resolves the name with
# lmap-replicas). There is no virtual IP to load-balance, which would scatter an episode's Acts.
apiVersion: v1
kind: Service
metadata:
  name: lmap-server-headless
  namespace: lmap
  labels: {app.kubernetes.io/name: lmap-server}
spec:
  clusterIP: None
  publishNotReadyAddresses: false
  selector: {app.kubernetes.io/name: lmap-server}
  ports:
    - {name: grpc, port: 50051, targetPort: grpc, protocol: TCP, appProtocol: grpc}
    - {name: metrics, port: 9090, targetPort: metrics, protocol: TCP, appProtocol: http}

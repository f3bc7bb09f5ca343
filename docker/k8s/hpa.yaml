# Autoscaling on open episodes per replica (lmap_sessions_active), served to the HPA as a Pods metric
# by prometheus-adapter (rule: seriesQuery 'lmap_sessions_active{namespace!="",pod!=""}',
# metricsQuery 'sum(<<.Series>>{<<.LabelMatchers>>}) by (<<.GroupBy>>)'). Queue time is the other good
# signal (p99 of lmap_act_queue_seconds over a few ms means the planner thread is saturated): expose
# histogram_quantile(0.99, sum by (pod, le) (rate(lmap_act_queue_seconds_bucket[2m]))) the same way.
# CPU utilisation is a poor signal: a replica with a budget fills its CPU at any load.
#
# Scaling changes the consistent-hash ring: clients that re-resolve the headless Service move ~1/N of
# NEW episodes; open episodes stay on their replica, except on a pod that is removed (scale-down ends
# its episodes). Hence the slow scale-down below, and scale-down only after sessions have drained.
apiVersion: autoscaling/v2
kind: HorizontalPodAutoscaler
metadata:
  name: lmap-server
  namespace: lmap
spec:
  scaleTargetRef: {apiVersion: apps/v1, kind: Deployment, name: lmap-server}
  minReplicas: 2
  maxReplicas: 16
  metrics:
    - type: Pods
      pods:
        metric: {name: lmap_sessions_active}
        target: {type: AverageValue, averageValue: "600"}   # of --max-sessions 1024
  behavior:
    scaleUp:
      stabilizationWindowSeconds: 60
      policies: [{type: Pods, value: 2, periodSeconds: 60}]
    scaleDown:
      stabilizationWindowSeconds: 900
      policies: [{type: Pods, value: 1, periodSeconds: 300}]

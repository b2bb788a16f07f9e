# Scaling and disruptions of the freespace replicas (serve-deployment.yaml).
#
# HorizontalPodAutoscaler on CPU: a replica's 2 workers saturate its 2 requested cores at about
# 5 requests/s of 640x480 photos with the int8 models (server/README.md), so 70 % of the request is the signal to add
# one; scale-down waits 5 minutes so a burst does not flap the pods (each start imports models
# for about 30 s before /readyz is 200).
apiVersion: autoscaling/v2
kind: HorizontalPodAutoscaler
metadata:
  name: freespace
  labels:
    app.kubernetes.io/name: freespace
    app.kubernetes.io/component: serve
spec:
  scaleTargetRef:
    apiVersion: apps/v1
    kind: Deployment
    name: freespace
  minReplicas: 2
  maxReplicas: 8
  metrics:
    - type: Resource
      resource:
        name: cpu
        target:
          type: Utilization
          averageUtilization: 70
  behavior:
    scaleUp:
      stabilizationWindowSeconds: 0
      policies:
        - type: Pods
          value: 2
          periodSeconds: 60
    scaleDown:
      stabilizationWindowSeconds: 300
      policies:
        - type: Pods
          value: 1
          periodSeconds: 60
---
# At most one replica down at a time for voluntary disruptions (node drains, upgrades): with the
# HPA's minimum of 2 one always serves.
apiVersion: policy/v1
kind: PodDisruptionBudget
metadata:
  name: freespace
  labels:
    app.kubernetes.io/name: freespace
    app.kubernetes.io/component: serve
spec:
  maxUnavailable: 1
  selector:
    matchLabels:
      app.kubernetes.io/name: freespace
      app.kubernetes.io/component: serve

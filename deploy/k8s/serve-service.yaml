# The Service in front of the freespace replicas (serve-deployment.yaml). Requests are spread
# over the ready pods (GET /readyz 200); no session affinity is needed: the server keeps no state
# between requests.
apiVersion: v1
kind: Service
metadata:
  name: freespace
  labels:
    app.kubernetes.io/name: freespace
    app.kubernetes.io/component: serve
spec:
  type: ClusterIP
  sessionAffinity: None
  selector:
    app.kubernetes.io/name: freespace
    app.kubernetes.io/component: serve
  ports:
    - name: http
      port: 80
      targetPort: http
      protocol: TCP

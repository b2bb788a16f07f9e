# freespace serve as replicas: POST /segment behind the Service (serve-service.yaml), scaled by
# the HorizontalPodAutoscaler and protected by the PodDisruptionBudget (serve-autoscaling.yaml).
# Every replica is stateless (no session, no cache, nothing a client must come back to); request
# ids are unique per replica (r<instance>-<n>, the instance in the `listening` log line).
#
# Models: the init container imports the three ONNX files of a read-only volume
# (freespace-model-files: pydnet_pp_indoor.onnx, deeplabv3_mnv2_ade20k.onnx,
# efficientnet_lite0_features.onnx, as `freespace models install --from` takes them) into an
# emptyDir, which the server reads (33 s and 650 MB peak RSS on 2 cores, measured 2026-12-22).
# To use the models baked into the image instead, drop the init container and both volumes and
# leave FREESPACE_MODELS unset (the image sets /opt/freespace/models).
#
# Probes and shutdown, in step with the server (server/README.md, "Serving as replicas"):
#   liveness  GET /healthz: 200 as soon as the process listens, also while models load;
#   readiness GET /readyz: 503 until every worker has loaded its models, then 200 (a degraded
#             pipeline stays 200: `degraded`/`missing_roles` in the body say what is missing);
#   preStop   sleep 5 s while the endpoints controller takes the pod out of the Service, then
#             SIGTERM: the server closes its listener, finishes in-flight requests for up to
#             FREESPACE_SHUTDOWN_GRACE (10 s) and exits 0;
#   terminationGracePeriodSeconds 30 >= 5 (preStop) + 10 (grace) + margin, so SIGKILL never
#             cuts a request that the grace allowed.
apiVersion: apps/v1
kind: Deployment
metadata:
  name: freespace
  labels:
    app.kubernetes.io/name: freespace
    app.kubernetes.io/component: serve
spec:
  replicas: 2
  revisionHistoryLimit: 3
  selector:
    matchLabels:
      app.kubernetes.io/name: freespace
      app.kubernetes.io/component: serve
  strategy:
    type: RollingUpdate
    rollingUpdate:
      maxSurge: 1
      maxUnavailable: 0
  template:
    metadata:
      labels:
        app.kubernetes.io/name: freespace
        app.kubernetes.io/component: serve
    spec:
      terminationGracePeriodSeconds: 30
      securityContext:
        runAsNonRoot: true
        runAsUser: 10001
        runAsGroup: 10001
        fsGroup: 10001
      initContainers:
        - name: models
          image: freespace:latest
          imagePullPolicy: IfNotPresent
          args: ["models", "install", "--from", "/model-files", "--models", "/models", "--offline"]
          resources:
            requests:
              cpu: "2"
              memory: 768Mi
            limits:
              memory: 1Gi
          volumeMounts:
            - name: model-files
              mountPath: /model-files
              readOnly: true
            - name: models
              mountPath: /models
      containers:
        - name: serve
          image: freespace:latest
          imagePullPolicy: IfNotPresent
          args: ["serve", "--web", "/opt/freespace/web"]
          env:
            - name: FREESPACE_ADDR
              value: "0.0.0.0:8080"
            - name: FREESPACE_MODELS
              value: /models
            - name: FREESPACE_WORKERS
              value: "2"
            - name: FREESPACE_QUEUE
              value: "16"
            - name: FREESPACE_SHUTDOWN_GRACE
              value: "10"
            - name: RUST_LOG
              value: info
          ports:
            - name: http
              containerPort: 8080
              protocol: TCP
          # From the load measurements (server/README.md): 2 workers keep both cores busy;
          # peak RSS under 16 clients 460 MiB with the int8 models, 830-845 MiB with the float
          # ones (a CPU without VNNI, 2026-12-22).
          resources:
            requests:
              cpu: "2"
              memory: 1Gi
            limits:
              memory: 1536Mi
          livenessProbe:
            httpGet:
              path: /healthz
              port: http
            periodSeconds: 10
            timeoutSeconds: 5
            failureThreshold: 6
          readinessProbe:
            httpGet:
              path: /readyz
              port: http
            periodSeconds: 5
            timeoutSeconds: 5
            failureThreshold: 2
          startupProbe:
            httpGet:
              path: /healthz
              port: http
            periodSeconds: 2
            failureThreshold: 30
          lifecycle:
            preStop:
              exec:
                command: ["sleep", "5"]
          securityContext:
            allowPrivilegeEscalation: false
            capabilities:
              drop: ["ALL"]
          volumeMounts:
            - name: models
              mountPath: /models
              readOnly: true
      volumes:
        - name: model-files
          persistentVolumeClaim:
            claimName: freespace-model-files
            readOnly: true
        - name: models
          emptyDir:
            sizeLimit: 256Mi

# Batch labelling as a Kubernetes Indexed Job: `freespace label` on 8 shards of an object-store
# prefix, 4 pods at a time. Each pod labels the photos whose name hashes to its shard
# (JOB_COMPLETION_INDEX of FREESPACE_SHARD_COUNT, which must equal `completions`), writes their
# masks (create-only: a retried index skips what it finished) and its run log
# label-log.<I>-of-8.json; `freespace merge` combines the logs afterwards.
#
# Failures, from the batch commands' exit codes (batch/src/lib.rs, `exit`):
#   1 some photos were bad input (reported in the run log): a retry would fail them again, so
#     that index fails (FailIndex) and the others go on;
#   2 a configuration error found before any work (arguments, credentials, models): every index
#     would hit it, so the whole Job fails (FailJob);
#   3 storage trouble mid-run: the default rule counts it against the index's
#     backoffLimitPerIndex and the retried pod resumes;
#   a pod evicted or preempted (condition DisruptionTarget) is retried without counting.
#
# Resources, measured 2026-12-22 with `/usr/bin/time -v freespace label --jobs 1` on hospital
# photos (812x550, default profile, float models on a CPU without VNNI, load average ~5):
# 1.29 CPU-seconds per photo (26.2 s for 20, 5.5 s for 4) and a peak RSS of 479 MiB (428 MiB
# for 4). Two cores label about 1.5 photos/s at best; a shard of 1000 photos is ~22 CPU-minutes.
# The init container's import: 30 CPU-seconds, 650 MB peak RSS.
apiVersion: batch/v1
kind: Job
metadata:
  name: freespace-label
  labels:
    app.kubernetes.io/name: freespace
    app.kubernetes.io/component: label
spec:
  completionMode: Indexed
  completions: 8
  parallelism: 4
  backoffLimitPerIndex: 2
  maxFailedIndexes: 2
  podFailurePolicy:
    rules:
      - action: FailJob
        onExitCodes:
          containerName: label
          operator: In
          values: [2]
      - action: FailIndex
        onExitCodes:
          containerName: label
          operator: In
          values: [1]
      - action: Ignore
        onPodConditions:
          - type: DisruptionTarget
            status: "True"
  ttlSecondsAfterFinished: 86400
  template:
    metadata:
      labels:
        app.kubernetes.io/name: freespace
        app.kubernetes.io/component: label
    spec:
      restartPolicy: Never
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
        - name: label
          image: freespace:latest
          imagePullPolicy: IfNotPresent
          args:
            - label
            - s3://my-bucket/photos
            - --out
            - s3://my-bucket/masks
            - --jobs
            - "1"
          env:
            - name: FREESPACE_SHARD_COUNT
              value: "8"
            - name: FREESPACE_MODELS
              value: /models
            - name: FREESPACE_SCRATCH
              value: /scratch
          # Object-store credentials (AWS_ACCESS_KEY_ID, AWS_SECRET_ACCESS_KEY, AWS_REGION,
          # AWS_ENDPOINT, or the GOOGLE_/AZURE_ ones) from a Secret.
          envFrom:
            - secretRef:
                name: freespace-store
                optional: true
          resources:
            requests:
              cpu: "2"
              memory: 640Mi
            limits:
              memory: 1Gi
          securityContext:
            allowPrivilegeEscalation: false
            capabilities:
              drop: ["ALL"]
          volumeMounts:
            - name: models
              mountPath: /models
              readOnly: true
            - name: scratch
              mountPath: /scratch
      volumes:
        - name: model-files
          persistentVolumeClaim:
            claimName: freespace-model-files
            readOnly: true
        - name: models
          emptyDir:
            sizeLimit: 256Mi
        - name: scratch
          emptyDir:
            sizeLimit: 2Gi

# simplace on Kubernetes: stateless replicas behind a Service, sharing a read-only index volume and their
# request records in Redis (so the links an answer carries work on whichever replica a request reaches).
# The index is built once (for example with `simplace index build` in a Job) onto the volume
# "simplace-index"; weights come from the volume "simplace-weights" (or are downloaded to the cache).
# Each replica follows a new index version by itself (SIMPLACE_INDEX_WATCH_S); sizing: docs/DEPLOYMENT.md.
apiVersion: apps/v1
kind: Deployment
metadata:
  name: simplace
  labels: {app.kubernetes.io/name: simplace}
spec:
  replicas: 2
  selector:
    matchLabels: {app.kubernetes.io/name: simplace}
  template:
    metadata:
      labels: {app.kubernetes.io/name: simplace}
    spec:
      # longer than the service's drain (SIMPLACE_DRAIN_TIMEOUT_S = 25 s) plus the preStop pause
      terminationGracePeriodSeconds: 45
      securityContext:
        runAsNonRoot: true
        runAsUser: 10001
        fsGroup: 10001
      containers:
        - name: api
          image: simplace:latest
          imagePullPolicy: IfNotPresent
          args: ["serve", "--index", "/index/current"]
          ports:
            - {name: http, containerPort: 8000}
          env:
            - {name: SIMPLACE_API_KEYS_FILE, value: /run/secrets/simplace/api_keys}
            - {name: SIMPLACE_MAX_CONCURRENCY, value: "2"}
            - {name: SIMPLACE_TORCH_THREADS, value: "1"}
            - {name: SIMPLACE_DRAIN_TIMEOUT_S, value: "25"}
            - {name: SIMPLACE_RECORDS, value: "redis://simplace-redis:6379/0"}
            - {name: SIMPLACE_INDEX_WATCH_S, value: "5"}
            - {name: SIMPLACE_INGEST_DIR, value: /spool}
          resources:
            requests: {cpu: "2", memory: 1Gi}
            limits: {cpu: "2", memory: 2Gi}
          # /readyz answers 200 only once the index is loaded, verified and has answered a probe query (and 503
          # again while draining): up to 5 minutes for a large index's first load
          startupProbe:
            httpGet: {path: /readyz, port: http}
            periodSeconds: 5
            failureThreshold: 60
          readinessProbe:
            httpGet: {path: /readyz, port: http}
            periodSeconds: 5
            failureThreshold: 2
          livenessProbe:
            httpGet: {path: /healthz, port: http}
            periodSeconds: 10
            failureThreshold: 3
          lifecycle:
            preStop:
              # let the endpoints controller take the pod out of the Service before SIGTERM
              exec: {command: ["python", "-c", "import time; time.sleep(5)"]}
          securityContext:
            allowPrivilegeEscalation: false
            readOnlyRootFilesystem: true
            capabilities: {drop: ["ALL"]}
          volumeMounts:
            - {name: index, mountPath: /index, readOnly: true}
            - {name: weights, mountPath: /weights, readOnly: true}
            - {name: api-keys, mountPath: /run/secrets/simplace, readOnly: true}
            - {name: cache, mountPath: /home/simplace/.cache}
            - {name: tmp, mountPath: /tmp}
            - {name: spool, mountPath: /spool}
      volumes:
        - name: index
          persistentVolumeClaim: {claimName: simplace-index, readOnly: true}
        - name: spool
          persistentVolumeClaim: {claimName: simplace-spool}
        - name: weights
          persistentVolumeClaim: {claimName: simplace-weights, readOnly: true}
        - name: api-keys
          secret: {secretName: simplace-api-keys}
        - name: cache
          emptyDir: {}
        - name: tmp
          emptyDir: {}
---
apiVersion: v1
kind: Service
metadata:
  name: simplace
  labels: {app.kubernetes.io/name: simplace}
spec:
  selector: {app.kubernetes.io/name: simplace}
  ports:
    - {name: http, port: 80, targetPort: http}
---
apiVersion: autoscaling/v2
kind: HorizontalPodAutoscaler
metadata:
  name: simplace
spec:
  scaleTargetRef: {apiVersion: apps/v1, kind: Deployment, name: simplace}
  minReplicas: 2
  maxReplicas: 20
  metrics:
    - type: Resource
      resource:
        name: cpu
        target: {type: Utilization, averageUtilization: 70}
---
apiVersion: v1
kind: PersistentVolumeClaim
metadata:
  name: simplace-index
spec:
  # the replicas mount it read-only; the one writer (the ingest CronJob, an index add Job) read-write
  accessModes: ["ReadWriteMany"]
  resources:
    requests: {storage: 2Gi}
---
apiVersion: v1
kind: PersistentVolumeClaim
metadata:
  name: simplace-weights
spec:
  accessModes: ["ReadOnlyMany"]
  resources:
    requests: {storage: 1Gi}
---
# At most one replica away at a time for voluntary disruptions (node drains, upgrades): the others serve.
apiVersion: policy/v1
kind: PodDisruptionBudget
metadata:
  name: simplace
spec:
  maxUnavailable: 1
  selector:
    matchLabels: {app.kubernetes.io/name: simplace}
---
# The shared request records: nothing on disk (they live SIMPLACE_RECORD_TTL_S, 15 minutes), memory bounded,
# the records closest to expiry evicted first. A restart loses only debug records; answers never depend on it.
apiVersion: apps/v1
kind: Deployment
metadata:
  name: simplace-redis
  labels: {app.kubernetes.io/name: simplace-redis}
spec:
  replicas: 1
  selector:
    matchLabels: {app.kubernetes.io/name: simplace-redis}
  template:
    metadata:
      labels: {app.kubernetes.io/name: simplace-redis}
    spec:
      securityContext:
        runAsNonRoot: true
        runAsUser: 999
      containers:
        - name: redis
          image: redis:7-alpine
          args: ["--save", "", "--appendonly", "no", "--maxmemory", "256mb", "--maxmemory-policy", "volatile-ttl"]
          ports:
            - {name: redis, containerPort: 6379}
          resources:
            requests: {cpu: 100m, memory: 300Mi}
            limits: {cpu: "1", memory: 384Mi}
          readinessProbe:
            tcpSocket: {port: redis}
            periodSeconds: 5
          securityContext:
            allowPrivilegeEscalation: false
            readOnlyRootFilesystem: true
            capabilities: {drop: ["ALL"]}
---
apiVersion: v1
kind: Service
metadata:
  name: simplace-redis
  labels: {app.kubernetes.io/name: simplace-redis}
spec:
  selector: {app.kubernetes.io/name: simplace-redis}
  ports:
    - {name: redis, port: 6379, targetPort: redis}
---
# Frames proposed by the fleet (POST /references), kept until the ingest job decides: every replica writes.
apiVersion: v1
kind: PersistentVolumeClaim
metadata:
  name: simplace-spool
spec:
  accessModes: ["ReadWriteMany"]
  resources:
    requests: {storage: 20Gi}
---
# The batch writer: the proposals through the quality gate, the accepted ones into a new index version (under
# the index's writer lock, waiting for another writer up to 10 minutes); the replicas follow the new version.
apiVersion: batch/v1
kind: CronJob
metadata:
  name: simplace-ingest
spec:
  schedule: "*/15 * * * *"
  concurrencyPolicy: Forbid
  jobTemplate:
    spec:
      backoffLimit: 2
      template:
        spec:
          restartPolicy: OnFailure
          securityContext:
            runAsNonRoot: true
            runAsUser: 10001
            fsGroup: 10001
          containers:
            - name: ingest
              image: simplace:latest
              args: ["index", "ingest", "--index", "/index/current", "--spool", "/spool", "--keep-per-place", "50",
                     "--wait", "600"]
              env:
                - {name: SIMPLACE_WEIGHTS_DIR, value: /weights}
              resources:
                requests: {cpu: "2", memory: 2Gi}
                limits: {cpu: "2", memory: 4Gi}
              securityContext:
                allowPrivilegeEscalation: false
                readOnlyRootFilesystem: true
                capabilities: {drop: ["ALL"]}
              volumeMounts:
                - {name: index, mountPath: /index}
                - {name: spool, mountPath: /spool}
                - {name: weights, mountPath: /weights, readOnly: true}
                - {name: cache, mountPath: /home/simplace/.cache}
                - {name: tmp, mountPath: /tmp}
          volumes:
            - name: index
              persistentVolumeClaim: {claimName: simplace-index}
            - name: spool
              persistentVolumeClaim: {claimName: simplace-spool}
            - name: weights
              persistentVolumeClaim: {claimName: simplace-weights, readOnly: true}
            - name: cache
              emptyDir: {}
            - name: tmp
              emptyDir: {}

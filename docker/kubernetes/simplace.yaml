# simplace on Kubernetes: stateless replicas behind a Service, sharing a read-only index volume.
# The index is built once (for example with `simplace index build` in a Job) onto the volume
# "simplace-index"; weights come from the volume "simplace-weights" (or are downloaded to the cache).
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
          resources:
            requests: {cpu: "2", memory: 1Gi}
            limits: {cpu: "2", memory: 2Gi}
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
      volumes:
        - name: index
          persistentVolumeClaim: {claimName: simplace-index, readOnly: true}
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
  accessModes: ["ReadOnlyMany"]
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

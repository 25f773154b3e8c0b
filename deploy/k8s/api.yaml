# The stateless API: a Deployment behind a Service, scaled by CPU. The same
# image as compose's `api` (efiln:latest; push it to your registry and set the
# name here). Secrets come from the Secret `efiln` (not in the repository):
#   kubectl create secret generic efiln \
#     --from-literal=EFILN_DATABASE_URL='postgresql+psycopg://efiln:...@db.example:5432/efiln' \
#     --from-literal=EFILN_API_KEYS=... --from-literal=EFILN_ADMIN_KEYS=...
# PostgreSQL is a managed or operator-run database (CloudNativePG, RDS, ...),
# named by that URL; bundles come from the PersistentVolumeClaim `efiln-models`
# (models.yaml), written by the trainer Job.
apiVersion: apps/v1
kind: Deployment
metadata:
  name: efiln-api
  labels: {app.kubernetes.io/name: efiln, app.kubernetes.io/component: api}
spec:
  replicas: 2
  selector:
    matchLabels: {app.kubernetes.io/name: efiln, app.kubernetes.io/component: api}
  strategy:
    type: RollingUpdate
    rollingUpdate: {maxUnavailable: 0, maxSurge: 1}  # a rollout never drops below the current replicas
  template:
    metadata:
      labels: {app.kubernetes.io/name: efiln, app.kubernetes.io/component: api}
    spec:
      # EFILN_SHUTDOWN_TIMEOUT_S (30 s) to drain requests in flight, and a margin
      terminationGracePeriodSeconds: 35
      securityContext:
        runAsNonRoot: true
        runAsUser: 10001
        runAsGroup: 10001
        fsGroup: 10001
      initContainers:
        # as compose's volume copy-up: the bundles baked into the image seed an
        # empty models volume (never overwriting what the trainer wrote)
        - name: seed-models
          image: efiln:latest
          command: ["cp", "-Rn", "/app/models/.", "/seed/"]
          securityContext: {readOnlyRootFilesystem: true, allowPrivilegeEscalation: false, capabilities: {drop: [ALL]}}
          volumeMounts:
            - {name: models, mountPath: /seed}
      containers:
        - name: api
          image: efiln:latest
          args: ["efiln", "serve", "--host", "0.0.0.0", "--port", "8000"]
          ports:
            - {name: http, containerPort: 8000}
          envFrom:
            - secretRef: {name: efiln}  # EFILN_DATABASE_URL, EFILN_API_KEYS, EFILN_ADMIN_KEYS
          env:
            - {name: EFILN_MODELS_DIR, value: /app/models}
            - {name: EFILN_LOG_LEVEL, value: info}
            - {name: EFILN_PROTECT_READS, value: "false"}
            - {name: EFILN_MIGRATE_ON_START, value: "false"}  # the efiln-migrate Job upgrades the schema
          readinessProbe:  # out of the Service until the default bundle is loaded and warmed
            httpGet: {path: /readyz, port: http}
            periodSeconds: 5
            failureThreshold: 2
          livenessProbe:
            httpGet: {path: /healthz, port: http}
            initialDelaySeconds: 20
            periodSeconds: 10
            timeoutSeconds: 3
          resources:
            requests: {cpu: 500m, memory: 512Mi}
            limits: {memory: 2Gi}
          securityContext:
            readOnlyRootFilesystem: true
            allowPrivilegeEscalation: false
            capabilities: {drop: [ALL]}
          volumeMounts:
            - {name: models, mountPath: /app/models, readOnly: true}  # the init container seeds it
            - {name: tmp, mountPath: /tmp}
            - {name: data, mountPath: /data}
      volumes:
        - name: models
          persistentVolumeClaim: {claimName: efiln-models}
        - name: tmp
          emptyDir: {medium: Memory, sizeLimit: 256Mi}
        - name: data  # the SQLite default's folder; unused with PostgreSQL
          emptyDir: {sizeLimit: 64Mi}
---
apiVersion: v1
kind: Service
metadata:
  name: efiln
  labels: {app.kubernetes.io/name: efiln}
spec:
  selector: {app.kubernetes.io/name: efiln, app.kubernetes.io/component: api}
  ports:
    - {name: http, port: 8000, targetPort: http}
---
apiVersion: autoscaling/v2
kind: HorizontalPodAutoscaler
metadata:
  name: efiln-api
spec:
  scaleTargetRef: {apiVersion: apps/v1, kind: Deployment, name: efiln-api}
  minReplicas: 2
  maxReplicas: 8
  metrics:
    - type: Resource
      resource:
        name: cpu
        target: {type: Utilization, averageUtilization: 70}
---
apiVersion: policy/v1
kind: PodDisruptionBudget
metadata:
  name: efiln-api
spec:
  minAvailable: 1
  selector:
    matchLabels: {app.kubernetes.io/name: efiln, app.kubernetes.io/component: api}

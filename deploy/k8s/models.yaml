# Bundles: one volume the trainer writes and every API pod reads
# (ReadWriteMany: NFS, CephFS, EFS, Filestore, ...).
apiVersion: v1
kind: PersistentVolumeClaim
metadata:
  name: efiln-models
spec:
  accessModes: [ReadWriteMany]
  resources:
    requests: {storage: 1Gi}
---
# A training run as a Job, with the trainer image (--target trainer). Then
# serve the new bundle: `kubectl rollout restart deployment/efiln-api` (a
# rolling update, readiness-gated), or SIGHUP every pod:
#   kubectl get pods -l app.kubernetes.io/component=api -o name \
#     | xargs -I{} kubectl exec {} -- sh -c 'kill -HUP 1'
apiVersion: batch/v1
kind: Job
metadata:
  generateName: efiln-train-
  labels: {app.kubernetes.io/name: efiln, app.kubernetes.io/component: trainer}
spec:
  backoffLimit: 0
  template:
    metadata:
      labels: {app.kubernetes.io/name: efiln, app.kubernetes.io/component: trainer}
    spec:
      restartPolicy: Never
      securityContext: {runAsNonRoot: true, runAsUser: 10001, runAsGroup: 10001, fsGroup: 10001}
      containers:
        - name: trainer
          image: efiln-trainer:latest
          args: ["efiln", "train", "--preset", "cpu", "--out", "/app/models"]
          resources:
            requests: {cpu: "2", memory: 4Gi}
          volumeMounts:
            - {name: models, mountPath: /app/models}
      volumes:
        - name: models
          persistentVolumeClaim: {claimName: efiln-models}

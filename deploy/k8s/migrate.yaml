# The store's schema, upgraded once per rollout: run this Job (a new name each
# time) before or with the new Deployment. The API pods only check the
# revision (EFILN_MIGRATE_ON_START=false) and answer ingest 503 until it is done;
# localization serves meanwhile.
#
#   kubectl create -f deploy/k8s/migrate.yaml
apiVersion: batch/v1
kind: Job
metadata:
  generateName: efiln-migrate-
  labels: {app.kubernetes.io/name: efiln, app.kubernetes.io/component: migrate}
spec:
  backoffLimit: 6  # the database may still be starting
  template:
    metadata:
      labels: {app.kubernetes.io/name: efiln, app.kubernetes.io/component: migrate}
    spec:
      restartPolicy: OnFailure
      securityContext: {runAsUser: 10001, runAsNonRoot: true}
      containers:
        - name: migrate
          image: efiln:latest
          args: ["efiln", "db", "upgrade"]
          envFrom:
            - secretRef: {name: efiln}  # EFILN_DATABASE_URL
          securityContext:
            readOnlyRootFilesystem: true
            allowPrivilegeEscalation: false
            capabilities: {drop: [ALL]}
          volumeMounts:
            - {name: tmp, mountPath: /tmp}
      volumes:
        - {name: tmp, emptyDir: {}}

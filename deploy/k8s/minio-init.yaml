# One-shot, idempotent: the bucket the app expects and the read-only presign account (a MinIO
# user whose only policy is s3:GetObject on that bucket), created with the `mc` client against
# the S3 server in dream-config. Run it once per cluster (and again after changing the keys):
#   kubectl delete job dream-minio-init --ignore-not-found && kubectl apply -f deploy/k8s/minio-init.yaml
# The image is the last MinIO release before the commit deploy/scripts/install-deps.sh builds.
apiVersion: batch/v1
kind: Job
metadata:
  name: dream-minio-init
  labels: {app: dream, component: minio-init}
spec:
  backoffLimit: 6
  template:
    metadata:
      labels: {app: dream, component: minio-init}
    spec:
      restartPolicy: OnFailure
      securityContext:
        runAsNonRoot: true
        runAsUser: 10001
      containers:
        - name: minio-init
          image: minio/minio:RELEASE.2025-10-15T17-29-55Z
          env:
            - {name: HOME, value: /tmp}  # mc keeps its aliases under $HOME/.mc
          envFrom:
            - configMapRef: {name: dream-config}
            - secretRef: {name: dream-secrets}
          command: ["sh", "-ec"]
          args:
            - |
              scheme=http; [ "$DREAM_S3_SECURE" = "true" ] && scheme=https
              mc alias set dream "$scheme://$DREAM_S3_ENDPOINT" "$DREAM_S3_ACCESS_KEY" "$DREAM_S3_SECRET_KEY" >/dev/null
              mc mb --ignore-existing "dream/$DREAM_S3_BUCKET"
              printf '{"Version":"2012-10-17","Statement":[{"Effect":"Allow","Action":["s3:GetObject"],"Resource":["arn:aws:s3:::%s/*"]}]}' "$DREAM_S3_BUCKET" > /tmp/dream-presign.json
              mc admin policy create dream dream-presign /tmp/dream-presign.json
              mc admin user add dream "$DREAM_S3_PRESIGN_ACCESS_KEY" "$DREAM_S3_PRESIGN_SECRET_KEY"
              mc admin policy attach dream dream-presign --user "$DREAM_S3_PRESIGN_ACCESS_KEY" \
                || mc admin user info dream "$DREAM_S3_PRESIGN_ACCESS_KEY" | grep -q dream-presign

# The Secret the Deployments read. This file carries NO values: create the real one with
#   kubectl create secret generic dream-secrets \
#     --from-literal=DREAM_DATABASE_URL='postgresql+psycopg://dream:PASS@postgres:5432/dream' \
#     --from-literal=DREAM_BROKER_URL='redis://:PASS@redis:6379/0' \
#     --from-literal=DREAM_S3_ACCESS_KEY='...' \
#     --from-literal=DREAM_S3_SECRET_KEY='...' \
#     --from-literal=DREAM_S3_PRESIGN_ACCESS_KEY='...' \
#     --from-literal=DREAM_S3_PRESIGN_SECRET_KEY='...' \
#     --from-literal=DREAM_SECRETS_KEY='...'
# (the presign pair: the read-only account deploy/k8s/minio-init.yaml creates; DREAM_SECRETS_KEY
# encrypts webhook secrets at rest)
# (or from your secret manager). Postgres, Redis and an S3 server are expected to be
# provided by the cluster / cloud; their endpoints go in dream-config below.
apiVersion: v1
kind: Secret
metadata:
  name: dream-secrets
type: Opaque
stringData: {}
---
apiVersion: v1
kind: ConfigMap
metadata:
  name: dream-config
data:
  DREAM_ENV: production
  DREAM_S3_ENDPOINT: minio:9000
  DREAM_S3_BUCKET: dream
  DREAM_S3_SECURE: "false"

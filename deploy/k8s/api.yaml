# Migrations (a Job: run once per release, before or with the API), API Deployment + Service.
# A Job's pod template cannot change in place: `kubectl delete job dream-migrate` before
# applying a new image.
apiVersion: batch/v1
kind: Job
metadata:
  name: dream-migrate
  labels: {app: dream, component: migrate}
spec:
  backoffLimit: 6
  template:
    metadata:
      labels: {app: dream, component: migrate}
    spec:
      restartPolicy: OnFailure
      securityContext:
        runAsNonRoot: true
        runAsUser: 10001
      containers:
        - name: migrate
          image: dream-api:local
          command: ["dream", "db", "upgrade"]
          envFrom:
            - configMapRef: {name: dream-config}
            - secretRef: {name: dream-secrets}
---
apiVersion: apps/v1
kind: Deployment
metadata:
  name: dream-api
  labels: {app: dream, component: api}
spec:
  replicas: 2
  selector:
    matchLabels: {app: dream, component: api}
  template:
    metadata:
      labels: {app: dream, component: api}
    spec:
      securityContext:
        runAsNonRoot: true
        runAsUser: 10001
      containers:
        - name: api
          image: dream-api:local
          command: ["dream", "serve", "--host", "0.0.0.0", "--port", "8000"]
          ports:
            - {name: http, containerPort: 8000}
          envFrom:
            - configMapRef: {name: dream-config}
            - secretRef: {name: dream-secrets}
          readinessProbe:
            httpGet: {path: /readyz, port: http}
            periodSeconds: 10
          livenessProbe:
            httpGet: {path: /healthz, port: http}
            periodSeconds: 20
          resources:
            requests: {cpu: 250m, memory: 512Mi}
            limits: {memory: 2Gi}
---
apiVersion: v1
kind: Service
metadata:
  name: dream-api
  labels: {app: dream, component: api}
spec:
  selector: {app: dream, component: api}
  ports:
    - {name: http, port: 80, targetPort: http}

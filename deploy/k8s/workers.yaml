# One Deployment per worker pool (dream worker --queues Q), and beat (one replica only).
# GPU pools use the dream-worker-gpu image and request nvidia.com/gpu.
---
apiVersion: apps/v1
kind: Deployment
metadata:
  name: dream-worker-ingest
  labels: {app: dream, component: worker-ingest}
spec:
  replicas: 1
  selector:
    matchLabels: {app: dream, component: worker-ingest}
  template:
    metadata:
      labels: {app: dream, component: worker-ingest}
    spec:
      securityContext:
        runAsNonRoot: true
        runAsUser: 10001
      terminationGracePeriodSeconds: 60
      containers:
        - name: worker-ingest
          image: dream-worker:local
          command: ["dream", "worker", "--queues", "ingest"]
          envFrom:
            - configMapRef: {name: dream-config}
            - secretRef: {name: dream-secrets}
          resources:
            requests: {cpu: 500m, memory: 1Gi}
            limits: {memory: 4Gi}
---
apiVersion: apps/v1
kind: Deployment
metadata:
  name: dream-worker-reconstruction
  labels: {app: dream, component: worker-reconstruction}
spec:
  replicas: 1
  selector:
    matchLabels: {app: dream, component: worker-reconstruction}
  template:
    metadata:
      labels: {app: dream, component: worker-reconstruction}
    spec:
      securityContext:
        runAsNonRoot: true
        runAsUser: 10001
      terminationGracePeriodSeconds: 60
      containers:
        - name: worker-reconstruction
          image: dream-worker-gpu:local
          command: ["dream", "worker", "--queues", "reconstruction"]
          envFrom:
            - configMapRef: {name: dream-config}
            - secretRef: {name: dream-secrets}
          resources:
            requests: {cpu: "1", memory: 4Gi}
            limits: {memory: 16Gi, nvidia.com/gpu: 1}
---
apiVersion: apps/v1
kind: Deployment
metadata:
  name: dream-worker-taskspec
  labels: {app: dream, component: worker-taskspec}
spec:
  replicas: 1
  selector:
    matchLabels: {app: dream, component: worker-taskspec}
  template:
    metadata:
      labels: {app: dream, component: worker-taskspec}
    spec:
      securityContext:
        runAsNonRoot: true
        runAsUser: 10001
      terminationGracePeriodSeconds: 60
      containers:
        - name: worker-taskspec
          image: dream-worker:local
          command: ["dream", "worker", "--queues", "taskspec"]
          envFrom:
            - configMapRef: {name: dream-config}
            - secretRef: {name: dream-secrets}
          resources:
            requests: {cpu: 500m, memory: 1Gi}
            limits: {memory: 4Gi}
---
apiVersion: apps/v1
kind: Deployment
metadata:
  name: dream-worker-tamp
  labels: {app: dream, component: worker-tamp}
spec:
  replicas: 1
  selector:
    matchLabels: {app: dream, component: worker-tamp}
  template:
    metadata:
      labels: {app: dream, component: worker-tamp}
    spec:
      securityContext:
        runAsNonRoot: true
        runAsUser: 10001
      terminationGracePeriodSeconds: 60
      containers:
        - name: worker-tamp
          image: dream-worker:local
          command: ["dream", "worker", "--queues", "tamp"]
          envFrom:
            - configMapRef: {name: dream-config}
            - secretRef: {name: dream-secrets}
          resources:
            requests: {cpu: 500m, memory: 1Gi}
            limits: {memory: 4Gi}
---
apiVersion: apps/v1
kind: Deployment
metadata:
  name: dream-worker-augment
  labels: {app: dream, component: worker-augment}
spec:
  replicas: 1
  selector:
    matchLabels: {app: dream, component: worker-augment}
  template:
    metadata:
      labels: {app: dream, component: worker-augment}
    spec:
      securityContext:
        runAsNonRoot: true
        runAsUser: 10001
      terminationGracePeriodSeconds: 60
      containers:
        - name: worker-augment
          image: dream-worker:local
          command: ["dream", "worker", "--queues", "augment"]
          envFrom:
            - configMapRef: {name: dream-config}
            - secretRef: {name: dream-secrets}
          resources:
            requests: {cpu: 500m, memory: 1Gi}
            limits: {memory: 4Gi}
---
apiVersion: apps/v1
kind: Deployment
metadata:
  name: dream-worker-render
  labels: {app: dream, component: worker-render}
spec:
  replicas: 1
  selector:
    matchLabels: {app: dream, component: worker-render}
  template:
    metadata:
      labels: {app: dream, component: worker-render}
    spec:
      securityContext:
        runAsNonRoot: true
        runAsUser: 10001
      terminationGracePeriodSeconds: 60
      containers:
        - name: worker-render
          image: dream-worker-gpu:local
          command: ["dream", "worker", "--queues", "render"]
          envFrom:
            - configMapRef: {name: dream-config}
            - secretRef: {name: dream-secrets}
          resources:
            requests: {cpu: "1", memory: 4Gi}
            limits: {memory: 16Gi, nvidia.com/gpu: 1}
---
apiVersion: apps/v1
kind: Deployment
metadata:
  name: dream-worker-assemble
  labels: {app: dream, component: worker-assemble}
spec:
  replicas: 1
  selector:
    matchLabels: {app: dream, component: worker-assemble}
  template:
    metadata:
      labels: {app: dream, component: worker-assemble}
    spec:
      securityContext:
        runAsNonRoot: true
        runAsUser: 10001
      terminationGracePeriodSeconds: 60
      containers:
        - name: worker-assemble
          image: dream-worker:local
          command: ["dream", "worker", "--queues", "assemble"]
          envFrom:
            - configMapRef: {name: dream-config}
            - secretRef: {name: dream-secrets}
          resources:
            requests: {cpu: 500m, memory: 1Gi}
            limits: {memory: 4Gi}
---
apiVersion: apps/v1
kind: Deployment
metadata:
  name: dream-worker-finetune
  labels: {app: dream, component: worker-finetune}
spec:
  replicas: 1
  selector:
    matchLabels: {app: dream, component: worker-finetune}
  template:
    metadata:
      labels: {app: dream, component: worker-finetune}
    spec:
      securityContext:
        runAsNonRoot: true
        runAsUser: 10001
      terminationGracePeriodSeconds: 60
      containers:
        - name: worker-finetune
          image: dream-worker-gpu:local
          command: ["dream", "worker", "--queues", "finetune"]
          envFrom:
            - configMapRef: {name: dream-config}
            - secretRef: {name: dream-secrets}
          resources:
            requests: {cpu: "1", memory: 4Gi}
            limits: {memory: 16Gi, nvidia.com/gpu: 1}
---
apiVersion: apps/v1
kind: Deployment
metadata:
  name: dream-beat
  labels: {app: dream, component: beat}
spec:
  replicas: 1
  strategy: {type: Recreate}
  selector:
    matchLabels: {app: dream, component: beat}
  template:
    metadata:
      labels: {app: dream, component: beat}
    spec:
      securityContext:
        runAsNonRoot: true
        runAsUser: 10001
      terminationGracePeriodSeconds: 60
      containers:
        - name: beat
          image: dream-worker:local
          command: ["dream", "beat"]
          envFrom:
            - configMapRef: {name: dream-config}
            - secretRef: {name: dream-secrets}
          resources:
            requests: {cpu: 500m, memory: 1Gi}
            limits: {memory: 4Gi}

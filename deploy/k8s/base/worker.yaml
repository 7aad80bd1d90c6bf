# Workers: stateless, any number; `kubectl scale deployment/dfd-worker --replicas=N`.
apiVersion: v1
kind: ConfigMap
metadata:
  name: dfd-worker-options
  labels:
    app.kubernetes.io/name: dfd
    app.kubernetes.io/component: worker
data:
  DFD_MODE: client
  DFD_CONNECT: tcp/dfd-router:7447
  DFD_RUN_ID: hopper-dfd
  # Rollout processes per pod; match the pod's CPU request.
  DFD_WORKERS: "1"
---
apiVersion: apps/v1
kind: Deployment
metadata:
  name: dfd-worker
  labels:
    app.kubernetes.io/name: dfd
    app.kubernetes.io/component: worker
spec:
  replicas: 4
  selector:
    matchLabels:
      app.kubernetes.io/name: dfd
      app.kubernetes.io/component: worker
  template:
    metadata:
      labels:
        app.kubernetes.io/name: dfd
        app.kubernetes.io/component: worker
    spec:
      securityContext:
        runAsNonRoot: true
        runAsUser: 10001
        runAsGroup: 10001
        fsGroup: 10001
        seccompProfile:
          type: RuntimeDefault
      containers:
        - name: worker
          image: dfd:0.1.0
          imagePullPolicy: IfNotPresent
          args: ["dfd-worker"]
          envFrom:
            - configMapRef:
                name: dfd-worker-options
          resources:
            requests:
              cpu: "1"
              memory: 512Mi
            limits:
              memory: 2Gi
          securityContext:
            allowPrivilegeEscalation: false
            capabilities:
              drop: ["ALL"]
          volumeMounts:
            - name: shm
              mountPath: /dev/shm
      volumes:
        # The shared noise table (256 MiB) lives in /dev/shm; a pod's default is 64 MiB.
        - name: shm
          emptyDir:
            medium: Memory
            sizeLimit: 1Gi

# The learner: one pod (a StatefulSet, so two learners never share the run directory), its run
# directory on a PersistentVolumeClaim so that a restarted pod resumes from the checkpoint.
apiVersion: v1
kind: ConfigMap
metadata:
  name: dfd-learner-options
  labels:
    app.kubernetes.io/name: dfd
    app.kubernetes.io/component: learner
data:
  # Wiring: a Zenoh client of the router.
  DFD_MODE: client
  DFD_CONNECT: tcp/dfd-router:7447
  DFD_RUN_ID: hopper-dfd
  DFD_RUN_DIR: /var/lib/dfd/runs/hopper-dfd
  # Continue from the checkpoint in DFD_RUN_DIR when there is one (a new run starts otherwise).
  DFD_RESUME: "true"
  # The run (any other `dfd-learner serve` option can be added as DFD_<NAME>).
  DFD_ENV: Hopper-v5
  DFD_METHOD: dfd
  DFD_SEED: "124"
  DFD_TOTAL_TIMESTEPS: "50000000"
  DFD_BATCH_SIZE: "auto"
---
apiVersion: v1
kind: Service
metadata:
  name: dfd-learner
  labels:
    app.kubernetes.io/name: dfd
    app.kubernetes.io/component: learner
spec:
  # Headless: the StatefulSet's governing Service; dfd-learner resolves to the learner pod, which
  # workers connect to directly in the secure overlay.
  clusterIP: None
  selector:
    app.kubernetes.io/name: dfd
    app.kubernetes.io/component: learner
  ports:
    - name: zenoh
      port: 7447
      targetPort: zenoh
      protocol: TCP
---
apiVersion: apps/v1
kind: StatefulSet
metadata:
  name: dfd-learner
  labels:
    app.kubernetes.io/name: dfd
    app.kubernetes.io/component: learner
spec:
  serviceName: dfd-learner
  replicas: 1
  selector:
    matchLabels:
      app.kubernetes.io/name: dfd
      app.kubernetes.io/component: learner
  template:
    metadata:
      labels:
        app.kubernetes.io/name: dfd
        app.kubernetes.io/component: learner
    spec:
      # Time to write a last checkpoint after the stop signal.
      terminationGracePeriodSeconds: 30
      securityContext:
        runAsNonRoot: true
        runAsUser: 10001
        runAsGroup: 10001
        fsGroup: 10001
        seccompProfile:
          type: RuntimeDefault
      containers:
        - name: learner
          image: dfd:0.1.0
          imagePullPolicy: IfNotPresent
          args: ["dfd-learner", "serve"]
          envFrom:
            - configMapRef:
                name: dfd-learner-options
          ports:
            - name: zenoh
              containerPort: 7447
              protocol: TCP
          resources:
            requests:
              cpu: "1"
              memory: 1Gi
            limits:
              memory: 4Gi
          securityContext:
            allowPrivilegeEscalation: false
            capabilities:
              drop: ["ALL"]
          volumeMounts:
            - name: runs
              mountPath: /var/lib/dfd
            - name: shm
              mountPath: /dev/shm
      volumes:
        # The shared noise table (256 MiB) lives in /dev/shm; a pod's default is 64 MiB.
        - name: shm
          emptyDir:
            medium: Memory
            sizeLimit: 1Gi
  volumeClaimTemplates:
    - metadata:
        name: runs
        labels:
          app.kubernetes.io/name: dfd
          app.kubernetes.io/component: learner
      spec:
        accessModes: ["ReadWriteOnce"]
        resources:
          requests:
            storage: 5Gi

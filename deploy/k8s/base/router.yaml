# The Zenoh router every dfd session connects to as a client. Its config is the content of
# deploy/zenoh/router.json5 (tests/deploy checks that the two are the same).
apiVersion: v1
kind: ConfigMap
metadata:
  name: dfd-router-config
  labels:
    app.kubernetes.io/name: dfd
    app.kubernetes.io/component: router
data:
  router.json5: |
    // Zenoh router for a dfd run: the learner and every worker connect to it as clients
    // (mode "client", connect tcp/<router>:7447). Used by docker-compose.yml (mounted into the
    // eclipse/zenoh image and passed as `-c`) and by deploy/k8s (from a ConfigMap).
    //
    // The same file loads in Python with zenoh.Config.from_file: tests/deploy/test_router_topology.py
    // runs a Python session in router mode from it and passes puts and queries between two clients.
    {
      mode: "router",

      listen: {
        // All interfaces of the container or pod; 7447/tcp is the only port a run needs.
        endpoints: ["tcp/0.0.0.0:7447"],
      },

      scouting: {
        // Multicast does not cross Docker or cluster networks, and every session is given the
        // router's endpoint explicitly, so there is nothing to discover.
        multicast: { enabled: false },
      },
    }
---
apiVersion: apps/v1
kind: Deployment
metadata:
  name: dfd-router
  labels:
    app.kubernetes.io/name: dfd
    app.kubernetes.io/component: router
spec:
  replicas: 1
  selector:
    matchLabels:
      app.kubernetes.io/name: dfd
      app.kubernetes.io/component: router
  template:
    metadata:
      labels:
        app.kubernetes.io/name: dfd
        app.kubernetes.io/component: router
    spec:
      containers:
        - name: router
          image: eclipse/zenoh:1.10.2
          args: ["-c", "/etc/zenoh/router.json5"]
          env:
            - name: RUST_LOG
              value: info
          ports:
            - name: zenoh
              containerPort: 7447
              protocol: TCP
          # Ready once the router accepts connections, so clients are not sent to it earlier.
          readinessProbe:
            tcpSocket:
              port: zenoh
            periodSeconds: 10
          resources:
            requests:
              cpu: 250m
              memory: 128Mi
            limits:
              memory: 512Mi
          securityContext:
            allowPrivilegeEscalation: false
            capabilities:
              drop: ["ALL"]
          volumeMounts:
            - name: config
              mountPath: /etc/zenoh
              readOnly: true
      volumes:
        - name: config
          configMap:
            name: dfd-router-config
---
apiVersion: v1
kind: Service
metadata:
  name: dfd-router
  labels:
    app.kubernetes.io/name: dfd
    app.kubernetes.io/component: router
spec:
  selector:
    app.kubernetes.io/name: dfd
    app.kubernetes.io/component: router
  ports:
    - name: zenoh
      port: 7447
      targetPort: zenoh
      protocol: TCP

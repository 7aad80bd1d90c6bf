# Workers connect to the learner's headless Service over mTLS with the worker certificate.
apiVersion: v1
kind: ConfigMap
metadata:
  name: dfd-worker-options
data:
  DFD_CONNECT: tls/dfd-learner:7447
  DFD_ZENOH_CONFIG: /etc/dfd/zenoh/worker-tls.json5
---
apiVersion: apps/v1
kind: Deployment
metadata:
  name: dfd-worker
spec:
  template:
    spec:
      containers:
        - name: worker
          volumeMounts:
            - name: tls
              mountPath: /etc/dfd/tls
              readOnly: true
      volumes:
        - name: tls
          secret:
            secretName: dfd-worker-tls
            defaultMode: 288  # 0440

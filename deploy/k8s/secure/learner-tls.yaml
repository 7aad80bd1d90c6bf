# The learner listens for workers over mTLS and filters what they may do (learner-acl.json5).
apiVersion: v1
kind: ConfigMap
metadata:
  name: dfd-learner-options
data:
  DFD_MODE: peer
  DFD_LISTEN: tls/0.0.0.0:7447
  DFD_CONNECT: null
  DFD_ZENOH_CONFIG: /etc/dfd/zenoh/learner-acl.json5
---
apiVersion: apps/v1
kind: StatefulSet
metadata:
  name: dfd-learner
spec:
  template:
    spec:
      containers:
        - name: learner
          volumeMounts:
            - name: tls
              mountPath: /etc/dfd/tls
              readOnly: true
      volumes:
        - name: tls
          secret:
            secretName: dfd-learner-tls
            # 0440: readable by the pod's group (fsGroup 10001) only.
            defaultMode: 288

# The TLS variant: workers connect straight to the learner over mutual TLS (tls/dfd-learner:7447);
# the learner listens on tls/0.0.0.0:7447 and enforces its access-control rules
# (deploy/zenoh/learner-acl.json5). There is no router.
#
# The certificates are two Secrets, created by hand and never committed (deploy/README.md):
#   DFD_TLS_EXTRA_SANS=DNS:dfd-learner deploy/tls/gen-certs.sh ./dfd-certs
#   kubectl create secret generic dfd-learner-tls --from-file=./dfd-certs/ca.pem \
#     --from-file=./dfd-certs/learner.pem --from-file=./dfd-certs/learner.key
#   kubectl create secret generic dfd-worker-tls --from-file=./dfd-certs/ca.pem \
#     --from-file=./dfd-certs/worker.pem --from-file=./dfd-certs/worker.key
#   kubectl apply -k deploy/k8s/secure
# Each is mounted at /etc/dfd/tls, where the Zenoh configs in the image (/etc/dfd/zenoh/, from
# deploy/zenoh/) look for their certificate files.
apiVersion: kustomize.config.k8s.io/v1beta1
kind: Kustomization
resources:
  - ../base
patches:
  - path: learner-tls.yaml
  - path: worker-tls.yaml
  # Workers reach the learner directly, so the router goes.
  - patch: |-
      $patch: delete
      apiVersion: apps/v1
      kind: Deployment
      metadata:
        name: dfd-router
  - patch: |-
      $patch: delete
      apiVersion: v1
      kind: Service
      metadata:
        name: dfd-router
  - patch: |-
      $patch: delete
      apiVersion: v1
      kind: ConfigMap
      metadata:
        name: dfd-router-config

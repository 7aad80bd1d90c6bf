# dfd on a cluster: a Zenoh router, the learner (one pod, its run directory on a
# PersistentVolumeClaim) and a worker Deployment whose replica count is the scaling knob.
#   kubectl apply -k deploy/k8s          (or deploy/k8s/base)
#   kubectl scale deployment/dfd-worker --replicas=32
# The TLS variant is the overlay in secure/ (deploy/README.md).
apiVersion: kustomize.config.k8s.io/v1beta1
kind: Kustomization
resources:
  - router.yaml
  - learner.yaml
  - worker.yaml

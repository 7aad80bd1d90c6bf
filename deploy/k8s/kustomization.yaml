# `kubectl apply -k deploy/k8s` deploys base/ (router, learner, workers over plain TCP);
# `kubectl apply -k deploy/k8s/secure` deploys the TLS variant instead (deploy/README.md).
apiVersion: kustomize.config.k8s.io/v1beta1
kind: Kustomization
resources:
  - base

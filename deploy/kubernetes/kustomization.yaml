# kubectl apply -k deploy/kubernetes (after creating the Secret semmapd-tokens, deploy/README.md).
apiVersion: kustomize.config.k8s.io/v1beta1
kind: Kustomization
resources:
  - configmap.yaml
  - service.yaml
  - statefulset.yaml

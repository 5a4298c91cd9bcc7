apiVersion: kustomize.config.k8s.io/v1beta1
kind: Kustomization
namespace: dacm
resources:
  - 00-namespace.yaml
  - 10-config.yaml
  - 20-services.yaml

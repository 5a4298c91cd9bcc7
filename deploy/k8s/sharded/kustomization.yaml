# The sharded layout: `kubectl apply -k deploy/k8s/sharded` (instead of deploy/k8s): the base,
# with its one tracker group and one deconflict group replaced by two shards of each.
apiVersion: kustomize.config.k8s.io/v1beta1
kind: Kustomization
namespace: dacm
resources:
  - ..
  - shards.yaml
patches:
  - patch: |-
      $patch: delete
      apiVersion: apps/v1
      kind: Deployment
      metadata:
        name: dacm-tracker
  - patch: |-
      $patch: delete
      apiVersion: apps/v1
      kind: Deployment
      metadata:
        name: dacm-deconflict

# kubectl apply -k docker/k8s   (the model PVC lmap-models and the image names are yours to provide)
apiVersion: kustomize.config.k8s.io/v1beta1
kind: Kustomization
resources:
  - namespace.yaml
  - deployment.yaml
  - service.yaml
  - pdb.yaml
  - hpa.yaml
  - prometheus-config.yaml

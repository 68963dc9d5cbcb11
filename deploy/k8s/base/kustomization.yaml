# andon on Kubernetes, GPU nodes (see docs/deploy.md, "Kubernetes").
#   kubectl create namespace andon
#   kubectl -n andon create secret generic andon-tokens \
#     --from-literal=ANDON_OPERATOR_TOKEN=... --from-literal=ANDON_VIEWER_TOKEN=...
#   kubectl apply -k deploy/k8s/base            # or deploy/k8s/overlays/cpu
# Set the image your registry holds with `images:` below (or `kustomize edit set image`).
apiVersion: kustomize.config.k8s.io/v1beta1
kind: Kustomization
namespace: andon
labels:
  - pairs:
      app.kubernetes.io/part-of: andon
resources:
  - namespace.yaml
  - redis.yaml
  - data-pvc.yaml
  - engine.yaml
  - engine-service.yaml
  - ingress.yaml
  - networkpolicy.yaml
configMapGenerator:
  # the same text as deploy/redis.conf (a test keeps the two equal)
  - name: andon-redis-config
    files:
      - redis.conf
images:
  - name: andon
    newName: andon
    newTag: gpu

# andon on Kubernetes, CPU-only nodes: the Mesa image (Dockerfile.cpu), no GPU request,
# more CPU for llvmpipe.   kubectl apply -k deploy/k8s/overlays/cpu
apiVersion: kustomize.config.k8s.io/v1beta1
kind: Kustomization
resources:
  - ../../base
images:
  - name: andon
    newName: andon
    newTag: cpu
patches:
  - target:
      kind: Deployment
      name: andon-engine
    patch: |-
      - op: remove
        path: /spec/template/spec/containers/0/resources/requests/nvidia.com~1gpu
      - op: remove
        path: /spec/template/spec/containers/0/resources/limits/nvidia.com~1gpu
      - op: remove
        path: /spec/template/spec/tolerations
  - target:
      kind: Deployment
      name: andon-engine
    patch: |-
      apiVersion: apps/v1
      kind: Deployment
      metadata:
        name: andon-engine
      spec:
        template:
          spec:
            containers:
              - name: engine
                env:
                  - name: ANDON_RENDERER
                    value: auto
                  - name: LP_NUM_THREADS
                    value: "4"
                resources:
                  requests:
                    cpu: "4"
                    memory: 4Gi
                  limits:
                    memory: 8Gi

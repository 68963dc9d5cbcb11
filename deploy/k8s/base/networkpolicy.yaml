# Only the engine nodes may talk to Redis (enforced where the network plugin supports
# NetworkPolicy).
apiVersion: networking.k8s.io/v1
kind: NetworkPolicy
metadata:
  name: andon-redis
  labels:
    app.kubernetes.io/name: andon
    app.kubernetes.io/component: redis
spec:
  podSelector:
    matchLabels:
      app.kubernetes.io/name: andon
      app.kubernetes.io/component: redis
  policyTypes: ["Ingress"]
  ingress:
    - from:
        - podSelector:
            matchLabels:
              app.kubernetes.io/name: andon
              app.kubernetes.io/component: engine
      ports:
        - protocol: TCP
          port: 6379

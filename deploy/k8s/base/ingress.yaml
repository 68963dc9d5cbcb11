# HTTP and WebSocket entry for headsets and the operator page (Traefik; WebSockets need no
# extra setting there). Only the service's public paths are routed: /metrics is not, so
# Prometheus scrapes the pods directly. Add a host and tls: for your site.
apiVersion: networking.k8s.io/v1
kind: Ingress
metadata:
  name: andon
  labels:
    app.kubernetes.io/name: andon
    app.kubernetes.io/component: engine
spec:
  ingressClassName: traefik
  rules:
    - http:
        paths:
          - path: /
            pathType: Exact
            backend:
              service:
                name: andon-engine
                port:
                  name: http
          - path: /static
            pathType: Prefix
            backend:
              service:
                name: andon-engine
                port:
                  name: http
          - path: /api
            pathType: Prefix
            backend:
              service:
                name: andon-engine
                port:
                  name: http
          - path: /ws
            pathType: Prefix
            backend:
              service:
                name: andon-engine
                port:
                  name: http

# One Service for all engine nodes.
# - sessionAffinity ClientIP keeps a client on one node when traffic reaches the Service's
#   cluster IP directly (in-cluster clients; a LoadBalancer/NodePort Service with
#   externalTrafficPolicy: Local). Ingress controllers usually pick endpoints themselves,
#   so behind the Ingress stickiness comes from the controller:
# - the traefik.* annotations turn on Traefik's sticky cookie for this Service (used by
#   ingress.yaml; k3s ships Traefik). Browsers (the operator page) keep the cookie; a
#   headset's stream is one long WebSocket and stays on its node for its whole life.
apiVersion: v1
kind: Service
metadata:
  name: andon-engine
  labels:
    app.kubernetes.io/name: andon
    app.kubernetes.io/component: engine
  annotations:
    traefik.ingress.kubernetes.io/service.sticky.cookie: "true"
    traefik.ingress.kubernetes.io/service.sticky.cookie.name: andon_node
    traefik.ingress.kubernetes.io/service.sticky.cookie.httponly: "true"
    traefik.ingress.kubernetes.io/service.sticky.cookie.samesite: strict
spec:
  type: ClusterIP
  selector:
    app.kubernetes.io/name: andon
    app.kubernetes.io/component: engine
  ports:
    - name: http
      port: 8000
      targetPort: http
  sessionAffinity: ClientIP
  sessionAffinityConfig:
    clientIP:
      timeoutSeconds: 10800

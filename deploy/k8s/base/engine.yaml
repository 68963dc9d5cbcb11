# The engine nodes: one GPU each. Tokens come from the Secret andon-tokens (keys
# ANDON_OPERATOR_TOKEN and ANDON_VIEWER_TOKEN); see secret.example.yaml.
apiVersion: apps/v1
kind: Deployment
metadata:
  name: andon-engine
  labels:
    app.kubernetes.io/name: andon
    app.kubernetes.io/component: engine
spec:
  replicas: 2
  revisionHistoryLimit: 3
  selector:
    matchLabels:
      app.kubernetes.io/name: andon
      app.kubernetes.io/component: engine
  strategy:
    type: RollingUpdate
    rollingUpdate:
      # replace one node at a time without needing a spare GPU
      maxSurge: 0
      maxUnavailable: 1
  template:
    metadata:
      labels:
        app.kubernetes.io/name: andon
        app.kubernetes.io/component: engine
    spec:
      automountServiceAccountToken: false
      enableServiceLinks: false
      terminationGracePeriodSeconds: 30
      securityContext:
        runAsNonRoot: true
        runAsUser: 10001
        runAsGroup: 10001
        fsGroup: 10001
        seccompProfile:
          type: RuntimeDefault
      tolerations:
        - key: nvidia.com/gpu
          operator: Exists
          effect: NoSchedule
      affinity:
        podAntiAffinity:
          preferredDuringSchedulingIgnoredDuringExecution:
            - weight: 100
              podAffinityTerm:
                topologyKey: kubernetes.io/hostname
                labelSelector:
                  matchLabels:
                    app.kubernetes.io/name: andon
                    app.kubernetes.io/component: engine
      containers:
        - name: engine
          image: andon:gpu
          imagePullPolicy: IfNotPresent
          args: ["serve"]
          ports:
            - name: http
              containerPort: 8000
          env:
            - name: ANDON_HOST
              value: "0.0.0.0"
            - name: ANDON_PORT
              value: "8000"
            - name: ANDON_DATA_DIR
              value: /var/lib/andon
            - name: ANDON_STORE
              value: redis://andon-redis:6379/0
            - name: ANDON_RENDERER
              value: gl
          envFrom:
            - secretRef:
                name: andon-tokens
          resources:
            requests:
              cpu: "2"
              memory: 4Gi
              nvidia.com/gpu: 1
            limits:
              memory: 8Gi
              nvidia.com/gpu: 1
          startupProbe:
            httpGet:
              path: /api/health
              port: http
            periodSeconds: 5
            timeoutSeconds: 3
            failureThreshold: 60
          # ready only once a scene is loaded ("ok"), or while cut off from Redis ("degraded",
          # still serving its streams)
          readinessProbe:
            exec:
              command:
                - python3
                - -c
                - >-
                  import json, sys, urllib.request as u;
                  r = u.urlopen('http://127.0.0.1:8000/api/health', timeout=4);
                  sys.exit(json.load(r).get('status') not in ('ok', 'degraded'))
            periodSeconds: 10
            timeoutSeconds: 5
            failureThreshold: 2
          livenessProbe:
            httpGet:
              path: /api/health
              port: http
            periodSeconds: 20
            timeoutSeconds: 5
            failureThreshold: 3
          securityContext:
            allowPrivilegeEscalation: false
            readOnlyRootFilesystem: true
            capabilities:
              drop: ["ALL"]
          volumeMounts:
            - name: data
              mountPath: /var/lib/andon
            - name: cache
              mountPath: /var/cache/andon
            - name: tmp
              mountPath: /tmp
      volumes:
        # shared by every node (ReadWriteMany): the lighting state lives in Redis, the scene
        # files here
        - name: data
          persistentVolumeClaim:
            claimName: andon-data
        - name: cache
          emptyDir: {}
        - name: tmp
          emptyDir:
            medium: Memory
            sizeLimit: 256Mi

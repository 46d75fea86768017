# Identical tissue replicas, a tissue per browser tab (--mode private). A session lives in one
# pod's memory only, so pods are interchangeable and the Ingress keeps a browser on its pod
# (ingress.yaml). Ready means "serving": a full pod stays in the Service's endpoints, so a
# student on it who reloads comes back to their own tissue (a new browser routed to a full pod
# is told the class is full). /api/ready (503 when full) is the "takes new sessions" signal
# for a balancer or autoscaler that can act on it; size replicas so that pods are rarely full.
apiVersion: apps/v1
kind: Deployment
metadata:
  name: tissue
  labels: {app.kubernetes.io/name: tissue}
spec:
  replicas: 3
  selector:
    matchLabels: {app.kubernetes.io/name: tissue}
  template:
    metadata:
      labels: {app.kubernetes.io/name: tissue}
    spec:
      securityContext:
        runAsNonRoot: true
        runAsUser: 1000
      containers:
        - name: tissue
          image: tissue:latest
          imagePullPolicy: IfNotPresent
          # --allow-host: the name the Ingress serves (ingress.yaml `host`); the kubelet's
          # probes use the pod IP, which a 0.0.0.0 bind accepts.
          args: ["tissue", "serve", "--host", "0.0.0.0", "--headless", "--port", "8080",
                 "--allow-host", "tissue.example.org",
                 "--mode", "private", "--workers", "2", "--max-sessions", "5", "--idle-minutes", "10",
                 # the Ingress controller's X-Forwarded-For names each student (per-client
                 # bounds); the pods are reached only through it (ClusterIP Service)
                 "--trusted-proxy", "10.0.0.0/8", "--trusted-proxy", "172.16.0.0/12",
                 "--trusted-proxy", "192.168.0.0/16"]
          env:
            - name: TISSUE_TOKEN
              valueFrom:
                secretKeyRef: {name: tissue-token, key: token}
          ports:
            - {name: http, containerPort: 8080}  # the viewer, its websocket and /api
          readinessProbe:
            # serving (not "has room": a full pod keeps its students, see the top)
            httpGet: {path: /api/health, port: http}
            periodSeconds: 5
            failureThreshold: 2
          livenessProbe:
            httpGet: {path: /api/health, port: http}
            initialDelaySeconds: 30
            periodSeconds: 20
            failureThreshold: 3
          resources:
            # --workers 2: two processes (one uses at most ~1.2 cores: Python's GIL), 4 tabs
            # each at >= 30 updates/s (docs/classroom.md); set --workers to the pod's cores
            # (auto reads the cgroup CPU quota; a request is no quota). Memory: ~280 MiB per process + ~9 MiB per tab.
            requests: {cpu: "2", memory: 1Gi}
            limits: {memory: 2Gi}

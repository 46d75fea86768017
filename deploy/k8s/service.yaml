apiVersion: v1
kind: Service
metadata:
  name: tissue
  labels: {app.kubernetes.io/name: tissue}
spec:
  selector: {app.kubernetes.io/name: tissue}
  # In-cluster clients (no Ingress): one client address stays on one pod.
  sessionAffinity: ClientIP
  sessionAffinityConfig:
    clientIP: {timeoutSeconds: 10800}
  ports:
    - {name: http, port: 8080, targetPort: http}

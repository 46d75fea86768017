# ingress-nginx with cookie affinity: a browser's page, websocket and REST calls stay on the
# pod that holds its session. Websockets need the long timeouts (a tab may stay open for a
# lecture). The viewer, its websocket and /api are one port of one backend, so the affinity
# cookie keeps a browser's REST calls on its pod too (a script sends the cookie it got).
apiVersion: networking.k8s.io/v1
kind: Ingress
metadata:
  name: tissue
  labels: {app.kubernetes.io/name: tissue}
  annotations:
    nginx.ingress.kubernetes.io/affinity: "cookie"
    nginx.ingress.kubernetes.io/affinity-mode: "persistent"
    nginx.ingress.kubernetes.io/session-cookie-name: "tissue_route"
    nginx.ingress.kubernetes.io/session-cookie-max-age: "86400"
    nginx.ingress.kubernetes.io/proxy-read-timeout: "3600"
    nginx.ingress.kubernetes.io/proxy-send-timeout: "3600"
spec:
  ingressClassName: nginx
  rules:
    - host: tissue.example.org  # also the pods' --allow-host (deployment.yaml)
      http:
        paths:
          - path: /
            pathType: Prefix
            backend:
              service:
                name: tissue
                port: {name: http}

# ingress-nginx with cookie affinity: a browser's page, websocket and REST calls stay on the
# pod that holds its session. Websockets need the long timeouts (a tab may stay open for a
# lecture). While the viewer and the API listen on two ports they are two backends here;
# the affinity cookie is per backend, so a REST client that drives a tab's session should
# address that pod (GET /api/sessions there lists it).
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
    - http:
        paths:
          - path: /api
            pathType: Prefix
            backend:
              service:
                name: tissue
                port: {name: api}
          - path: /
            pathType: Prefix
            backend:
              service:
                name: tissue
                port: {name: viewer}

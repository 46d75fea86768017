# The REST token of every replica. Replace the value, or create it without a file:
#   kubectl create secret generic tissue-token --from-literal=token="$(openssl rand -base64 24)"
apiVersion: v1
kind: Secret
metadata:
  name: tissue-token
  labels: {app.kubernetes.io/name: tissue}
type: Opaque
stringData:
  token: CHANGE-ME-before-applying

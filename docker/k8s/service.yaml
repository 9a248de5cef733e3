# Clients inside the cluster use the Service cylindtrack: it selects the
# router (router.yaml), not the pods, so a session's requests all reach the
# pod that holds its lease. The headless Service cylindtrack-pods gives the
# StatefulSet's pods their stable names (cylindtrack-0.cylindtrack-pods, ...),
# over which the router hashes.
#
# Both listeners speak TLS ([tls] in the ConfigMap, and the router terminates
# it with the same certificate): appProtocol https, where ALPN picks HTTP/2
# for gRPC. Never kubernetes.io/h2c, which is HTTP/2 in the clear and would
# send a gateway or mesh that honours it to a TLS port in plain text.
apiVersion: v1
kind: Service
metadata:
  name: cylindtrack
  labels: { app.kubernetes.io/name: cylindtrack }
spec:
  selector: { app.kubernetes.io/name: cylindtrack-router }
  ports:
    - { name: grpc, port: 50051, targetPort: grpc, appProtocol: https }
    - { name: http, port: 8080, targetPort: http, appProtocol: https }
---
apiVersion: v1
kind: Service
metadata:
  name: cylindtrack-pods
  labels: { app.kubernetes.io/name: cylindtrack }
spec:
  clusterIP: None
  selector: { app.kubernetes.io/name: cylindtrack }
  ports:
    - { name: grpc, port: 50051, targetPort: grpc, appProtocol: https }
    - { name: http, port: 8080, targetPort: http, appProtocol: https }

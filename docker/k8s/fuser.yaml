# The fleet fuser beside the replicas (docs/fleet-scale.md): `cylindtrack
# fuse` in the same image, reading every replica's frames from NATS
# JetStream. A Deployment: a fuser keeps nothing on disk, its leases and
# checkpoints are in JetStream's key-value buckets, and any pod takes any
# shard. Two pods share the tenants out; when one dies, the other takes its
# shards over once their leases run out (fuse.lease_secs).
apiVersion: apps/v1
kind: Deployment
metadata:
  name: cylindtrack-fuser
  labels: { app.kubernetes.io/name: cylindtrack-fuser }
spec:
  replicas: 2
  selector:
    matchLabels: { app.kubernetes.io/name: cylindtrack-fuser }
  template:
    metadata:
      labels: { app.kubernetes.io/name: cylindtrack-fuser }
    spec:
      # A stopping fuser writes each tenant's last checkpoint and gives its
      # leases up, so that the other takes over at once.
      terminationGracePeriodSeconds: 15
      containers:
        - name: fuser
          image: cylindtrack:latest
          command: ["cylindtrack", "fuse"]
          args: ["--config", "/etc/cylindtrack/cylindtrack.toml", "--grpc-addr", "0.0.0.0:50053", "--http-addr", "0.0.0.0:8081"]
          ports:
            - { name: grpc, containerPort: 50053 }
            - { name: http, containerPort: 8081 }
          # The ConfigMap's TLS applies to the fuser's doors too.
          readinessProbe:
            httpGet: { path: /readyz, port: http, scheme: HTTPS }
            periodSeconds: 5
          livenessProbe:
            httpGet: { path: /healthz, port: http, scheme: HTTPS }
            periodSeconds: 10
          resources:
            requests: { cpu: "1", memory: 256Mi }
            limits: { memory: 1Gi }
          volumeMounts:
            - { name: config, mountPath: /etc/cylindtrack/cylindtrack.toml, subPath: cylindtrack.toml, readOnly: true }
            - { name: keys, mountPath: /etc/cylindtrack/keys, readOnly: true }
            - { name: tls, mountPath: /etc/cylindtrack/tls, readOnly: true }
      volumes:
        - name: config
          configMap: { name: cylindtrack }
        - name: keys
          secret: { secretName: cylindtrack-keys }
        - name: tls
          secret: { secretName: cylindtrack-tls }

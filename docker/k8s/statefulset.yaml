# A StatefulSet, not a Deployment: its pods keep their names
# (cylindtrack-0, cylindtrack-1, ... under the headless Service
# cylindtrack-pods), and the router (router.yaml) hashes sessions over those
# names. So a session's gRPC and HTTP requests reach the same pod (its event
# streams are served only there), and the ring stays the same when a pod
# restarts with a new IP. A restarted pod keeps its replica id. To scale,
# change replicas here and the router's endpoint lists together
# (tools/check_deploy.py checks that they agree).
apiVersion: apps/v1
kind: StatefulSet
metadata:
  name: cylindtrack
  labels: { app.kubernetes.io/name: cylindtrack }
spec:
  replicas: 2
  serviceName: cylindtrack-pods
  # Pods hold nothing on disk (the store is PostgreSQL): no need to start
  # them one after another.
  podManagementPolicy: Parallel
  selector:
    matchLabels: { app.kubernetes.io/name: cylindtrack }
  # One pod at a time: while it restarts, its sessions move to the others
  # (drain, checkpoints, released leases), where the router's retry finds them.
  updateStrategy:
    type: RollingUpdate
  template:
    metadata:
      labels: { app.kubernetes.io/name: cylindtrack }
    spec:
      # Longer than drain_timeout_secs: a stopping pod drains its streams,
      # writes a checkpoint of every session and gives up their leases.
      terminationGracePeriodSeconds: 30
      containers:
        - name: cylindtrack
          image: cylindtrack:latest
          args: ["--config", "/etc/cylindtrack/cylindtrack.toml"]
          # An optional Secret with CYLINDTRACK__STORE__URL (with its password)
          # overrides the ConfigMap's store.url.
          envFrom:
            - secretRef: { name: cylindtrack-db, optional: true }
          env:
            # The lease owner's name: the pod's stable name, so logs and the
            # sessions table agree.
            - name: CYLINDTRACK__STORE__REPLICA_ID
              valueFrom: { fieldRef: { fieldPath: metadata.name } }
          ports:
            - { name: grpc, containerPort: 50051 }
            - { name: http, containerPort: 8080 }
          # Open without a credential, over the TLS the listeners speak.
          readinessProbe:
            httpGet: { path: /readyz, port: http, scheme: HTTPS }
            periodSeconds: 5
          livenessProbe:
            httpGet: { path: /healthz, port: http, scheme: HTTPS }
            periodSeconds: 10
          resources:
            requests: { cpu: "1", memory: 512Mi }
            limits: { memory: 2Gi }
          volumeMounts:
            - { name: config, mountPath: /etc/cylindtrack/cylindtrack.toml, subPath: cylindtrack.toml, readOnly: true }
            - { name: keys, mountPath: /etc/cylindtrack/keys, readOnly: true }
            - { name: tls, mountPath: /etc/cylindtrack/tls, readOnly: true }
      volumes:
        - name: config
          configMap: { name: cylindtrack }
        # Mounted as directories, not subPath: Kubernetes updates them in
        # place when the Secrets change, and the service reloads them.
        - name: keys
          secret: { secretName: cylindtrack-keys }
        - name: tls
          secret: { secretName: cylindtrack-tls }

apiVersion: v1
kind: ConfigMap
metadata:
  name: cylindtrack
  labels: { app.kubernetes.io/name: cylindtrack }
data:
  cylindtrack.toml: |
    grpc_addr = "0.0.0.0:50051"
    http_addr = "0.0.0.0:8080"
    drain_timeout_secs = 20.0

    [sessions]
    idle_timeout_secs = 600.0

    [store]
    # With a password: the Secret cylindtrack-db sets CYLINDTRACK__STORE__URL.
    url = "postgres://cylindtrack@postgres:5432/cylindtrack"
    history = "all"
    checkpoint_every = 30
    lease_secs = 10.0

    # Keys from the Secret cylindtrack-keys (key keys.toml), mounted by the
    # Deployment; edit the Secret to add, rotate or revoke a key without a
    # restart (the file is re-read when the volume updates):
    #   cylindtrack keygen --name fleet-a --tenant fleet-a --role writer >> keys.toml
    #   kubectl create secret generic cylindtrack-keys --from-file=keys.toml
    [auth]
    keys_file = "/etc/cylindtrack/keys/keys.toml"

    # Certificates from the TLS Secret cylindtrack-tls (kubectl create secret
    # tls cylindtrack-tls --cert=... --key=...; add ca.crt to it for mTLS),
    # reloaded when cert-manager or an operator renews them.
    [tls]
    cert = "/etc/cylindtrack/tls/tls.crt"
    key = "/etc/cylindtrack/tls/tls.key"

    # Every answered frame to JetStream, for the fuser processes
    # (fuser.yaml). NATS with JetStream is not part of these files: any
    # server 2.9 or later reachable as nats:4222 (e.g. the NATS Helm chart).
    [nats]
    url = "nats://nats:4222"

    [fuse]
    # Every fuser process of the fleet uses the same number.
    shards = 16

    [log]
    json = true

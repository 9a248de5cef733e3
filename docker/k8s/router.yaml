# Sticky routing in the cluster: Envoy hashes the `x-session-id` header
# (ring hash) over the StatefulSet's stable pod names, as docker/envoy.yaml
# does over replica-a and replica-b, so every request of a session reaches
# the pod that holds its lease. Both doors hash the names, not the addresses
# (use_hostname_for_hashing), so the gRPC and the HTTP ring agree: a
# session's event streams are served only by the pod that tracks it.
# Each router builds the same ring from the same names, so two of them route
# alike. The Service cylindtrack (service.yaml) selects these pods.
#
# TLS: clients' TLS ends here, with the pods' certificate (the Secret
# cylindtrack-tls, re-read when it is renewed), and Envoy speaks TLS again
# to the pods. API keys pass through in the headers. With mutual TLS to
# clients (tls.client_ca), give Envoy a client certificate of its own for
# the inner hop and verify clients here instead (README, Securing a deployment).
apiVersion: v1
kind: ConfigMap
metadata:
  name: cylindtrack-router
  labels: { app.kubernetes.io/name: cylindtrack-router, app.kubernetes.io/part-of: cylindtrack }
data:
  # The certificate as an SDS file: Envoy reloads it when the Secret's
  # mount changes (a static certificate would be read once, at start).
  sds.yaml: |
    resources:
      - "@type": type.googleapis.com/envoy.extensions.transport_sockets.tls.v3.Secret
        name: server
        tls_certificate:
          certificate_chain: { filename: /etc/envoy/tls/tls.crt }
          private_key: { filename: /etc/envoy/tls/tls.key }
          # Kubernetes swaps the Secret's files by renaming a directory link.
          watched_directory: { path: /etc/envoy/tls }
  envoy.yaml: |
    # A node name is what path-based SDS needs.
    node: { id: cylindtrack-router, cluster: cylindtrack-router }
    static_resources:
      listeners:
        - name: grpc
          address:
            socket_address: { address: 0.0.0.0, port_value: 50051 }
          filter_chains:
            - transport_socket:
                name: envoy.transport_sockets.tls
                typed_config:
                  "@type": type.googleapis.com/envoy.extensions.transport_sockets.tls.v3.DownstreamTlsContext
                  common_tls_context:
                    alpn_protocols: ["h2"]
                    tls_certificate_sds_secret_configs:
                      - name: server
                        sds_config:
                          path_config_source:
                            path: /etc/envoy/config/sds.yaml
                            watched_directory: { path: /etc/envoy/tls }
              filters:
                - name: envoy.filters.network.http_connection_manager
                  typed_config:
                    "@type": type.googleapis.com/envoy.extensions.filters.network.http_connection_manager.v3.HttpConnectionManager
                    stat_prefix: grpc
                    codec_type: HTTP2
                    # A Track stream is quiet for as long as its robot
                    # pauses: no idle limit; HTTP/2 pings (as the replicas
                    # send) find the clients that are gone.
                    stream_idle_timeout: 0s
                    http2_protocol_options:
                      connection_keepalive: { interval: 20s, timeout: 20s }
                    route_config:
                      name: grpc
                      virtual_hosts:
                        - name: cylindtrack
                          domains: ["*"]
                          routes:
                            - match: { prefix: "/" }
                              route:
                                cluster: cylindtrack_grpc
                                # A Track stream lasts as long as its session.
                                timeout: 0s
                                hash_policy:
                                  - header: { header_name: x-session-id }
                                # A session another pod holds (UNAVAILABLE,
                                # naming the owner) or a pod that is gone:
                                # the next hosts of the ring.
                                retry_policy:
                                  retry_on: "unavailable,reset,connect-failure"
                                  num_retries: 2
                                  retry_host_predicate:
                                    - name: envoy.retry_host_predicates.previous_hosts
                                      typed_config:
                                        "@type": type.googleapis.com/envoy.extensions.retry.host.previous_hosts.v3.PreviousHostsPredicate
                                  host_selection_retry_max_attempts: 3
                    http_filters:
                      - name: envoy.filters.http.router
                        typed_config:
                          "@type": type.googleapis.com/envoy.extensions.filters.http.router.v3.Router
        - name: http
          address:
            socket_address: { address: 0.0.0.0, port_value: 8080 }
          filter_chains:
            - transport_socket:
                name: envoy.transport_sockets.tls
                typed_config:
                  "@type": type.googleapis.com/envoy.extensions.transport_sockets.tls.v3.DownstreamTlsContext
                  common_tls_context:
                    alpn_protocols: ["h2", "http/1.1"]
                    tls_certificate_sds_secret_configs:
                      - name: server
                        sds_config:
                          path_config_source:
                            path: /etc/envoy/config/sds.yaml
                            watched_directory: { path: /etc/envoy/tls }
              filters:
                - name: envoy.filters.network.http_connection_manager
                  typed_config:
                    "@type": type.googleapis.com/envoy.extensions.filters.network.http_connection_manager.v3.HttpConnectionManager
                    stat_prefix: http
                    # Event streams send a keep-alive every
                    # events.keepalive_secs (15 s): one idle for a minute
                    # has lost its subscriber.
                    stream_idle_timeout: 60s
                    route_config:
                      name: http
                      virtual_hosts:
                        - name: cylindtrack
                          domains: ["*"]
                          routes:
                            - match: { prefix: "/" }
                              route:
                                cluster: cylindtrack_http
                                # Event streams last as long as their
                                # subscriber: Envoy's default (15 s) would
                                # cut every one.
                                timeout: 0s
                                hash_policy:
                                  - header: { header_name: x-session-id }
                    http_filters:
                      - name: envoy.filters.http.router
                        typed_config:
                          "@type": type.googleapis.com/envoy.extensions.filters.http.router.v3.Router
      clusters:
        - name: cylindtrack_grpc
          type: STRICT_DNS
          lb_policy: RING_HASH
          common_lb_config:
            consistent_hashing_lb_config: { use_hostname_for_hashing: true }
          typed_extension_protocol_options:
            envoy.extensions.upstreams.http.v3.HttpProtocolOptions:
              "@type": type.googleapis.com/envoy.extensions.upstreams.http.v3.HttpProtocolOptions
              explicit_http_config:
                http2_protocol_options: {}
          # The pods listen on TLS. They are reached by name inside the
          # cluster, which their certificate need not name: add a
          # validation_context (trusted_ca, match_typed_subject_alt_names)
          # where it does.
          transport_socket:
            name: envoy.transport_sockets.tls
            typed_config:
              "@type": type.googleapis.com/envoy.extensions.transport_sockets.tls.v3.UpstreamTlsContext
              common_tls_context:
                alpn_protocols: ["h2"]
          health_checks:
            - timeout: 1s
              interval: 5s
              unhealthy_threshold: 2
              healthy_threshold: 1
              grpc_health_check: {}
          load_assignment:
            cluster_name: cylindtrack_grpc
            endpoints:
              - lb_endpoints:
                  - endpoint: { address: { socket_address: { address: cylindtrack-0.cylindtrack-pods, port_value: 50051 } } }
                  - endpoint: { address: { socket_address: { address: cylindtrack-1.cylindtrack-pods, port_value: 50051 } } }
        - name: cylindtrack_http
          type: STRICT_DNS
          lb_policy: RING_HASH
          common_lb_config:
            consistent_hashing_lb_config: { use_hostname_for_hashing: true }
          transport_socket:
            name: envoy.transport_sockets.tls
            typed_config:
              "@type": type.googleapis.com/envoy.extensions.transport_sockets.tls.v3.UpstreamTlsContext
          health_checks:
            - timeout: 1s
              interval: 5s
              unhealthy_threshold: 2
              healthy_threshold: 1
              http_health_check: { path: /readyz }
          load_assignment:
            cluster_name: cylindtrack_http
            endpoints:
              - lb_endpoints:
                  - endpoint: { address: { socket_address: { address: cylindtrack-0.cylindtrack-pods, port_value: 8080 } } }
                  - endpoint: { address: { socket_address: { address: cylindtrack-1.cylindtrack-pods, port_value: 8080 } } }
---
apiVersion: apps/v1
kind: Deployment
metadata:
  name: cylindtrack-router
  labels: { app.kubernetes.io/name: cylindtrack-router, app.kubernetes.io/part-of: cylindtrack }
spec:
  replicas: 2
  selector:
    matchLabels: { app.kubernetes.io/name: cylindtrack-router }
  strategy:
    type: RollingUpdate
    rollingUpdate: { maxUnavailable: 0, maxSurge: 1 }
  template:
    metadata:
      labels: { app.kubernetes.io/name: cylindtrack-router, app.kubernetes.io/part-of: cylindtrack }
    spec:
      containers:
        - name: envoy
          image: envoyproxy/envoy:v1.31-latest
          args: ["envoy", "-c", "/etc/envoy/config/envoy.yaml"]
          ports:
            - { name: grpc, containerPort: 50051 }
            - { name: http, containerPort: 8080 }
          # Envoy's admin port stays closed: a listener accepting is what
          # there is to probe.
          readinessProbe:
            tcpSocket: { port: http }
            periodSeconds: 5
          livenessProbe:
            tcpSocket: { port: http }
            periodSeconds: 10
          resources:
            requests: { cpu: 250m, memory: 128Mi }
            limits: { memory: 512Mi }
          volumeMounts:
            - { name: config, mountPath: /etc/envoy/config, readOnly: true }
            - { name: tls, mountPath: /etc/envoy/tls, readOnly: true }
      volumes:
        - name: config
          configMap: { name: cylindtrack-router }
        # A directory, not subPath: Kubernetes updates it in place when the
        # Secret is renewed, and the SDS file's watch sees that.
        - name: tls
          secret: { secretName: cylindtrack-tls }

# Sticky sessions: ring-hash load balancing on the `x-session-id` header, so
# that every frame of a session reaches the replica that holds its lease.
# When a replica goes away, only its sessions move (ring hash), and the new
# replica takes them over from their last checkpoint once the lease expires.
# Both clusters hash the replicas' names, not their addresses
# (use_hostname_for_hashing): the addresses differ by port between the gRPC
# and the HTTP cluster, which would give them different rings and send a
# session's HTTP requests (its event streams among them, served only by the
# replica that tracks it) elsewhere than its gRPC stream. Names also keep the
# ring when a container restarts with a new address.
static_resources:
  listeners:
    - name: grpc
      address:
        socket_address: { address: 0.0.0.0, port_value: 50051 }
      filter_chains:
        - filters:
            - name: envoy.filters.network.http_connection_manager
              typed_config:
                "@type": type.googleapis.com/envoy.extensions.filters.network.http_connection_manager.v3.HttpConnectionManager
                stat_prefix: grpc
                codec_type: HTTP2
                stream_idle_timeout: 0s
                route_config:
                  name: grpc
                  virtual_hosts:
                    - name: cylindtrack
                      domains: ["*"]
                      routes:
                        - match: { prefix: "/" }
                          route:
                            cluster: cylindtrack_grpc
                            timeout: 0s
                            hash_policy:
                              - header: { header_name: x-session-id }
                            # A session another replica holds (UNAVAILABLE,
                            # naming the owner: after a replica came back,
                            # the ring sends its sessions home while the
                            # replica that took them over still holds them)
                            # or a replica that is gone: retry on the next
                            # hosts of the ring (tools/chaos.py routes so).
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
        - filters:
            - name: envoy.filters.network.http_connection_manager
              typed_config:
                "@type": type.googleapis.com/envoy.extensions.filters.network.http_connection_manager.v3.HttpConnectionManager
                stat_prefix: http
                # The event streams (/v1/events, /v1/sessions/{id}/events, the
                # web view's feed) send a keep-alive every events.keepalive_secs
                # (15 s): an idle stream is a gone subscriber, never a quiet one.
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
                            # Event streams last as long as their subscriber:
                            # Envoy's default (15 s) would cut every one.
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
              - endpoint: { address: { socket_address: { address: replica-a, port_value: 50051 } } }
              - endpoint: { address: { socket_address: { address: replica-b, port_value: 50051 } } }
    - name: cylindtrack_http
      type: STRICT_DNS
      lb_policy: RING_HASH
      common_lb_config:
        consistent_hashing_lb_config: { use_hostname_for_hashing: true }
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
              - endpoint: { address: { socket_address: { address: replica-a, port_value: 8080 } } }
              - endpoint: { address: { socket_address: { address: replica-b, port_value: 8080 } } }

# Prometheus alerting rules over cylindtrack's /metrics (docs: README,
# "Dashboards and alerts"). tests/ops_kit.rs checks every metric named here
# is served and that this file has the rule-file structure.
groups:
  - name: cylindtrack
    rules:
      - alert: CylindtrackStoreDegraded
        expr: max by (instance) (cylindtrack_store_degraded) > 0
        for: 2m
        labels:
          severity: warning
        annotations:
          summary: "The database is not taking writes on {{ $labels.instance }}: history is buffered, then dropped"
      - alert: CylindtrackHistoryDropped
        expr: sum by (instance) (increase(cylindtrack_store_dropped_total[5m])) > 0
        for: 0m
        labels:
          severity: critical
        annotations:
          summary: "{{ $value }} history rows dropped in 5 minutes on {{ $labels.instance }} (store queue full)"
      - alert: CylindtrackStoreWritesFailing
        expr: sum by (instance) (rate(cylindtrack_store_write_errors_total[5m])) > 0
        for: 5m
        labels:
          severity: warning
        annotations:
          summary: "Database batches failing on {{ $labels.instance }} for 5 minutes"
      - alert: CylindtrackBusEventsDropped
        expr: sum by (instance, reason) (increase(cylindtrack_nats_dropped_total[5m])) > 0
        for: 0m
        labels:
          severity: warning
        annotations:
          summary: "{{ $value }} events not published to NATS in 5 minutes on {{ $labels.instance }} ({{ $labels.reason }})"
      - alert: CylindtrackBusBacklog
        expr: max by (instance) (cylindtrack_nats_queue_depth) > 1000
        for: 5m
        labels:
          severity: warning
        annotations:
          summary: "Over 1000 events waiting for NATS on {{ $labels.instance }} for 5 minutes: the bus is down or slow"
      - alert: CylindtrackKeysReloadFailed
        expr: max by (instance) (cylindtrack_auth_keys_stale) > 0
        for: 1m
        labels:
          severity: critical
        annotations:
          summary: "auth.keys_file did not reload on {{ $labels.instance }}: the keys in force are older than the file (revocations included)"
      - alert: CylindtrackQuotaRefusals
        expr: sum by (instance, resource, scope) (rate(cylindtrack_quota_refusals_total[5m])) > 1
        for: 10m
        labels:
          severity: info
        annotations:
          summary: "Over one request a second refused by the {{ $labels.scope }} quota on {{ $labels.resource }} on {{ $labels.instance }}"
      - alert: CylindtrackDetectorQueueSaturated
        expr: histogram_quantile(0.99, sum by (instance, le) (rate(cylindtrack_detector_queue_seconds_bucket[5m]))) > 0.1
        for: 5m
        labels:
          severity: warning
        annotations:
          summary: "Image frames wait over 100 ms (p99) for the detector on {{ $labels.instance }}; queued: see cylindtrack_detector_queue_depth"
      # SLO: 99 % of frames answered within 10 ms (server side). Burn-rate
      # alerts over two windows each (the multiwindow rule of the SRE
      # workbook): 14.4x for 1 h and 5 m pages, 6x for 6 h and 30 m tickets.
      - alert: CylindtrackFrameLatencySLOFastBurn
        expr: |
          (1 - sum(rate(cylindtrack_frame_seconds_bucket{le="0.01"}[1h])) / sum(rate(cylindtrack_frame_seconds_count[1h]))) > 14.4 * 0.01
          and
          (1 - sum(rate(cylindtrack_frame_seconds_bucket{le="0.01"}[5m])) / sum(rate(cylindtrack_frame_seconds_count[5m]))) > 14.4 * 0.01
        for: 2m
        labels:
          severity: critical
        annotations:
          summary: "Frames over 10 ms are burning the latency SLO 14x too fast"
      - alert: CylindtrackFrameLatencySLOSlowBurn
        expr: |
          (1 - sum(rate(cylindtrack_frame_seconds_bucket{le="0.01"}[6h])) / sum(rate(cylindtrack_frame_seconds_count[6h]))) > 6 * 0.01
          and
          (1 - sum(rate(cylindtrack_frame_seconds_bucket{le="0.01"}[30m])) / sum(rate(cylindtrack_frame_seconds_count[30m]))) > 6 * 0.01
        for: 15m
        labels:
          severity: warning
        annotations:
          summary: "Frames over 10 ms are burning the latency SLO 6x too fast"
      - alert: CylindtrackFrameErrors
        expr: sum by (instance) (rate(cylindtrack_frame_errors_total{code=~"INTERNAL|UNAVAILABLE|ABORTED|RESOURCE_EXHAUSTED"}[5m])) / sum by (instance) (rate(cylindtrack_frames_total[5m])) > 0.01
        for: 10m
        labels:
          severity: warning
        annotations:
          summary: "Over 1 % of frames refused for the server's reasons on {{ $labels.instance }}"
      - alert: CylindtrackLeaseTakeovers
        expr: sum(increase(cylindtrack_sessions_taken_over_total[10m])) > 0
        for: 0m
        labels:
          severity: info
        annotations:
          summary: "{{ $value }} sessions taken over from a replica whose lease expired (a replica died or was cut off)"
      - alert: CylindtrackFleetFuserBehind
        expr: max by (instance) (cylindtrack_fleet_lag_seconds) > 5
        for: 2m
        labels:
          severity: warning
        annotations:
          summary: "The fleet fuser on {{ $labels.instance }} is {{ $value }} s behind the robots' frames: add fuser processes or shards (docs/fleet-scale.md)"
      - alert: CylindtrackFleetUnfused
        expr: sum(cylindtrack_fuse_shards) < 16
        for: 5m
        labels:
          severity: critical
        annotations:
          summary: "Only {{ $value }} of the 16 fuse shards are held: some tenants have no fleet fuser (fuse.shards is 16 in the ConfigMap)"

# Alert rules for kf-service, on the series of docs/protocol.md (Metrics).
#
#   promtool check rules deploy/prometheus/kf-rules.yml
#   promtool test rules deploy/prometheus/kf-rules.test.yml    (a case for every rule)
#
# These are for operations (the hospital's IT, the biomedical engineers), not for the
# surgeon: the navigation UI hears kf-service's own alerts on the bus within a frame or
# two. A rule here says that something needs a person, and who: every alert carries
# `severity` (critical: the navigation is or may be wrong now; warning: degraded, act
# soon) and a description with what to look at first (docs/deploy.md, Monitoring).
groups:
  - name: kf-service
    rules:
      # -- the service itself ----------------------------------------------------------
      - alert: KfServiceDown
        # The scrape fails: the process is gone, hung, or its metrics endpoint is
        # unreachable (a certificate problem shows here too). 15 s = three scrapes, so
        # that one lost scrape does not page anyone.
        expr: up{job="kf-service"} == 0
        for: 15s
        labels:
          severity: critical
        annotations:
          summary: "kf-service {{ $labels.instance }} is not answering scrapes"
          description: "Prometheus cannot scrape {{ $labels.instance }}: no filtered positions may be reaching the navigation UI. Check the process (systemctl status / docker compose ps) and its log."

      # -- the input ---------------------------------------------------------------------
      - alert: KfStreamSilent
        # A (tracker, array) stream that had frames in the last 15 min has had none for
        # 30 s: a tracker host, its cable, or its certificate. Limited to 15 min so that
        # the end of a procedure (the tracker switched off) does not alert for ever. A
        # standby files nothing (kf_serving 0): an instance that stepped down is not silent.
        expr: |
          increase(kf_stream_frames_received_total[30s]) == 0
            and increase(kf_stream_frames_received_total[15m]) > 0
            unless on (job, instance) kf_serving == 0
        for: 10s
        labels:
          severity: warning
        annotations:
          summary: "No frames from {{ $labels.tracker }}/{{ $labels.array }} for 30 s"
          description: "kf-service {{ $labels.instance }} has received nothing from stream {{ $labels.tracker }}/{{ $labels.array }} for at least 30 s after receiving frames. If a procedure is under way: check the tracker host, its network link and the router's log."

      - alert: KfFramesRejected
        # Raw frames refused as a whole, by reason (malformed, invalid, duplicate,
        # out_of_order): a tracker misconfigured, a clock stepped, or a publisher that
        # should not be there. None is expected in a working room.
        expr: sum by (job, instance, reason) (increase(kf_frames_rejected_total[5m])) > 0
        labels:
          severity: warning
        annotations:
          summary: "kf-service {{ $labels.instance }} rejects frames: {{ $labels.reason }}"
          description: "{{ $value | printf \"%.0f\" }} raw frames rejected as {{ $labels.reason }} in the last 5 min. The service's log names the key and the reason (rate-limited)."

      - alert: KfFramesDropped
        # Frames the service never received, inferred from seq gaps: lost between the
        # tracker and the service (the tracker's own link, the router, the network).
        expr: sum by (job, instance) (increase(kf_frames_dropped_total[5m])) > 0
        labels:
          severity: warning
        annotations:
          summary: "Frames lost on the way to kf-service {{ $labels.instance }}"
          description: "{{ $value | printf \"%.0f\" }} frames never reached the service in the last 5 min (seq gaps). The filter predicts across them; check the tracker's network link and the router host's load."

      # -- the service's capacity ------------------------------------------------------
      - alert: KfFramesShed
        # Frames shed rather than published late (overload.max_age_ms): the service
        # cannot keep up with this stream. The array's `overload` alert is active too.
        expr: sum by (job, instance, tracker, array) (increase(kf_stream_frames_shed_total[1m])) > 0
        labels:
          severity: warning
        annotations:
          summary: "kf-service {{ $labels.instance }} sheds frames of {{ $labels.tracker }}/{{ $labels.array }}"
          description: "{{ $value | printf \"%.0f\" }} frames of {{ $labels.tracker }}/{{ $labels.array }} shed in the last minute to keep every published position fresh. The host is short of CPU (another process, too many arrays for one instance)."

      - alert: KfLatencyHigh
        # p99 of the frame's age at publish (t_pub - t_capture) over 10 ms, for 1 min.
        # Meaningful only with synchronised clocks (docs/deploy.md, Clocks): a clock
        # offset between the tracker and the service host shows up here as latency.
        expr: |
          histogram_quantile(0.99,
            sum by (job, instance, le) (rate(kf_latency_seconds_bucket[1m]))) > 0.010
        for: 1m
        labels:
          severity: warning
        annotations:
          summary: "Frame age p99 {{ $value | humanizeDuration }} at kf-service {{ $labels.instance }}"
          description: "99 % of published positions were younger than {{ $value | humanizeDuration }} over the last minute (limit 10 ms). Check the network and, first, the clock synchronisation of the tracker and service hosts (chronyc tracking / pmc)."

      # -- what the service reports about the tracking ----------------------------------
      - alert: KfFiducialLost
        # A fiducial absent for more than alerts.lost_after_frames: its position is not
        # published. The UI shows it; operations see that it lasts.
        expr: kf_active_alerts{kind="lost"} > 0
        for: 10s
        labels:
          severity: critical
        annotations:
          summary: "{{ $value | printf \"%.0f\" }} fiducial(s) lost at kf-service {{ $labels.instance }}"
          description: "A `lost` alert has been active for 10 s: a fiducial is not seen by the tracker (covered, out of view, or a marker missing). The state queryable (kf/service/{instance}/state) lists which."

      - alert: KfFiducialOccluded
        # A fiducial's measurement is shifted by a step (a translucent cover) while the
        # rest of the array agrees.
        expr: kf_active_alerts{kind="occluded"} > 0
        for: 10s
        labels:
          severity: warning
        annotations:
          summary: "{{ $value | printf \"%.0f\" }} fiducial(s) occluded at kf-service {{ $labels.instance }}"
          description: "An `occluded` alert has been active for 10 s: a marker's reading is shifted (blood, a drape). The array's pose is rebuilt from the others; the marker should be cleaned."

      - alert: KfOverload
        # An array's frames are being shed (its `overload` alert is active).
        expr: kf_active_alerts{kind="overload"} > 0
        labels:
          severity: warning
        annotations:
          summary: "kf-service {{ $labels.instance }} is overloaded ({{ $value | printf \"%.0f\" }} arrays)"
          description: "The service sheds frames of {{ $value | printf \"%.0f\" }} array(s) to publish only fresh positions. See KfFramesShed for which, and the host's CPU."

# promtool test rules deploy/prometheus/kf-rules.test.yml
#
# For every rule of kf-rules.yml: a case where it fires (labels and annotations as an
# operator will read them) and one where it must not. Series are sampled every 5 s,
# as prometheus.yml scrapes.
rule_files:
  - kf-rules.yml

evaluation_interval: 5s

tests:
  # -- KfServiceDown --------------------------------------------------------------------
  - name: a failing scrape for 15 s is the service down; a single failed scrape is not
    interval: 5s
    input_series:
      - series: 'up{job="kf-service", instance="kf-service:9464"}'
        # up for 30 s, one failed scrape, up again, then down from 60 s on
        values: "1 1 1 1 1 1 0 1 1 1 1 1 0 0 0 0 0"
    alert_rule_test:
      - eval_time: 35s
        alertname: KfServiceDown
        exp_alerts: []
      - eval_time: 80s
        alertname: KfServiceDown
        exp_alerts:
          - exp_labels:
              severity: critical
              job: kf-service
              instance: kf-service:9464
            exp_annotations:
              summary: "kf-service kf-service:9464 is not answering scrapes"
              description: "Prometheus cannot scrape kf-service:9464: no filtered positions may be reaching the navigation UI. Check the process (systemctl status / docker compose ps) and its log."

  # -- KfStreamSilent -------------------------------------------------------------------
  - name: a stream that stops is silent after 30 s, until 15 min have passed; one that goes on is not
    interval: 5s
    input_series:
      # cam0/femur: 1000 frames per 5 s for 1 min, then nothing
      - series: 'kf_stream_frames_received_total{job="kf-service", instance="kf-service:9464", tracker="cam0", array="femur"}'
        values: "0+1000x12 12000x200"
      # cam0/tibia: frames all along
      - series: 'kf_stream_frames_received_total{job="kf-service", instance="kf-service:9464", tracker="cam0", array="tibia"}'
        values: "0+1000x212"
    alert_rule_test:
      - eval_time: 1m
        alertname: KfStreamSilent
        exp_alerts: []
      - eval_time: 2m
        alertname: KfStreamSilent
        exp_alerts:
          - exp_labels:
              severity: warning
              job: kf-service
              instance: kf-service:9464
              tracker: cam0
              array: femur
            exp_annotations:
              summary: "No frames from cam0/femur for 30 s"
              description: "kf-service kf-service:9464 has received nothing from stream cam0/femur for at least 30 s after receiving frames. If a procedure is under way: check the tracker host, its network link and the router's log."
      # 15 min after its last frame the stopped stream is no longer news
      - eval_time: 17m
        alertname: KfStreamSilent
        exp_alerts: []

  - name: an instance that steps down to standby stops receiving, and is not silent for it
    interval: 5s
    input_series:
      # or-a served cam0/femur for 1 min, then stood by (its standby took over)
      - series: 'kf_stream_frames_received_total{job="kf-service", instance="or-a:9464", tracker="cam0", array="femur"}'
        values: "0+1000x12 12000x60"
      - series: 'kf_serving{job="kf-service", instance="or-a:9464"}'
        values: "1x12 0x60"
      # or-b stood by for 1 min, then served it
      - series: 'kf_stream_frames_received_total{job="kf-service", instance="or-b:9464", tracker="cam0", array="femur"}'
        values: "0x12 0+1000x60"
      - series: 'kf_serving{job="kf-service", instance="or-b:9464"}'
        values: "0x12 1x60"
    alert_rule_test:
      - eval_time: 3m
        alertname: KfStreamSilent
        exp_alerts: []

  # -- KfFramesRejected -----------------------------------------------------------------
  - name: rejected frames alert by reason, and stop 5 min after the last one
    interval: 5s
    input_series:
      - series: 'kf_frames_rejected_total{job="kf-service", instance="kf-service:9464", reason="malformed"}'
        values: "0x12 0+2x12 24x100"
      - series: 'kf_frames_rejected_total{job="kf-service", instance="kf-service:9464", reason="duplicate"}'
        values: "0x124"
    alert_rule_test:
      - eval_time: 55s
        alertname: KfFramesRejected
        exp_alerts: []
      - eval_time: 2m
        alertname: KfFramesRejected
        exp_alerts:
          - exp_labels:
              severity: warning
              job: kf-service
              instance: kf-service:9464
              reason: malformed
            exp_annotations:
              summary: "kf-service kf-service:9464 rejects frames: malformed"
              description: "22 raw frames rejected as malformed in the last 5 min. The service's log names the key and the reason (rate-limited)."
      - eval_time: 8m
        alertname: KfFramesRejected
        exp_alerts: []

  # -- KfFramesDropped ------------------------------------------------------------------
  - name: frames lost on the way alert; a clean link does not
    interval: 5s
    input_series:
      - series: 'kf_frames_dropped_total{job="kf-service", instance="kf-service:9464"}'
        values: "0x12 3 3 3 3 3 3 3 3 3 3 3 3"
    alert_rule_test:
      - eval_time: 55s
        alertname: KfFramesDropped
        exp_alerts: []
      - eval_time: 65s
        alertname: KfFramesDropped
        exp_alerts:
          - exp_labels:
              severity: warning
              job: kf-service
              instance: kf-service:9464
            exp_annotations:
              summary: "Frames lost on the way to kf-service kf-service:9464"
              description: "3 frames never reached the service in the last 5 min (seq gaps). The filter predicts across them; check the tracker's network link and the router host's load."

  # -- KfFramesShed ---------------------------------------------------------------------
  - name: shedding alerts per stream, only for the stream that sheds
    interval: 5s
    input_series:
      - series: 'kf_stream_frames_shed_total{job="kf-service", instance="kf-service:9464", tracker="cam0", array="femur"}'
        values: "0x6 0+10x6"
      - series: 'kf_stream_frames_shed_total{job="kf-service", instance="kf-service:9464", tracker="cam0", array="tibia"}'
        values: "0x12"
    alert_rule_test:
      - eval_time: 30s
        alertname: KfFramesShed
        exp_alerts: []
      - eval_time: 60s
        alertname: KfFramesShed
        exp_alerts:
          - exp_labels:
              severity: warning
              job: kf-service
              instance: kf-service:9464
              tracker: cam0
              array: femur
            exp_annotations:
              summary: "kf-service kf-service:9464 sheds frames of cam0/femur"
              description: "50 frames of cam0/femur shed in the last minute to keep every published position fresh. The host is short of CPU (another process, too many arrays for one instance)."

  # -- KfLatencyHigh --------------------------------------------------------------------
  # 200 frames/s, 1000 per 5 s scrape. Low: all under 5 ms. High: 2 % above 10 ms, so
  # the p99 lies between the 10 ms and 20 ms bounds.
  - name: frame age p99 over 10 ms for a minute alerts; under it does not
    interval: 5s
    input_series:
      - series: 'kf_latency_seconds_bucket{job="kf-service", instance="kf-service:9464", le="0.005"}'
        values: "0+1000x12 12000+980x24"
      - series: 'kf_latency_seconds_bucket{job="kf-service", instance="kf-service:9464", le="0.01"}'
        values: "0+1000x12 12000+980x24"
      - series: 'kf_latency_seconds_bucket{job="kf-service", instance="kf-service:9464", le="0.02"}'
        values: "0+1000x12 12000+1000x24"
      - series: 'kf_latency_seconds_bucket{job="kf-service", instance="kf-service:9464", le="+Inf"}'
        values: "0+1000x12 12000+1000x24"
    alert_rule_test:
      - eval_time: 60s
        alertname: KfLatencyHigh
        exp_alerts: []
      # high from 60 s on; the 1 min rate window is all high from 2 min; + 1 min `for`
      - eval_time: 3m
        alertname: KfLatencyHigh
        exp_alerts:
          - exp_labels:
              severity: warning
              job: kf-service
              instance: kf-service:9464
            exp_annotations:
              summary: "Frame age p99 15ms at kf-service kf-service:9464"
              description: "99 % of published positions were younger than 15ms over the last minute (limit 10 ms). Check the network and, first, the clock synchronisation of the tracker and service hosts (chronyc tracking / pmc)."

  # -- KfFiducialLost, KfFiducialOccluded, KfOverload -----------------------------------
  - name: active lost, occluded and overload alerts are operations alerts; missing and stale are not
    interval: 5s
    input_series:
      - series: 'kf_active_alerts{job="kf-service", instance="kf-service:9464", kind="lost"}'
        values: "0 0 1 1 1 1 1 1 0"
      - series: 'kf_active_alerts{job="kf-service", instance="kf-service:9464", kind="occluded"}'
        values: "0 0 2 2 2 2 2 2 2"
      - series: 'kf_active_alerts{job="kf-service", instance="kf-service:9464", kind="overload"}'
        values: "0 0 0 0 1 1 1 1 1"
      - series: 'kf_active_alerts{job="kf-service", instance="kf-service:9464", kind="missing"}'
        values: "3 3 3 3 3 3 3 3 3"
      - series: 'kf_active_alerts{job="kf-service", instance="kf-service:9464", kind="stale"}'
        values: "1 1 1 1 1 1 1 1 1"
    alert_rule_test:
      - eval_time: 5s
        alertname: KfFiducialLost
        exp_alerts: []
      - eval_time: 30s
        alertname: KfFiducialLost
        exp_alerts:
          - exp_labels:
              severity: critical
              job: kf-service
              instance: kf-service:9464
              kind: lost
            exp_annotations:
              summary: "1 fiducial(s) lost at kf-service kf-service:9464"
              description: "A `lost` alert has been active for 10 s: a fiducial is not seen by the tracker (covered, out of view, or a marker missing). The state queryable (kf/service/{instance}/state) lists which."
      - eval_time: 40s
        alertname: KfFiducialLost
        exp_alerts: []
      - eval_time: 15s
        alertname: KfFiducialOccluded
        exp_alerts: []
      - eval_time: 30s
        alertname: KfFiducialOccluded
        exp_alerts:
          - exp_labels:
              severity: warning
              job: kf-service
              instance: kf-service:9464
              kind: occluded
            exp_annotations:
              summary: "2 fiducial(s) occluded at kf-service kf-service:9464"
              description: "An `occluded` alert has been active for 10 s: a marker's reading is shifted (blood, a drape). The array's pose is rebuilt from the others; the marker should be cleaned."
      - eval_time: 15s
        alertname: KfOverload
        exp_alerts: []
      - eval_time: 20s
        alertname: KfOverload
        exp_alerts:
          - exp_labels:
              severity: warning
              job: kf-service
              instance: kf-service:9464
              kind: overload
            exp_annotations:
              summary: "kf-service kf-service:9464 is overloaded (1 arrays)"
              description: "The service sheds frames of 1 array(s) to publish only fresh positions. See KfFramesShed for which, and the host's CPU."

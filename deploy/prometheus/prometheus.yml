# Prometheus for an operating room's kf-service: scrapes its /metrics and evaluates the
# alert rules in kf-rules.yml (their promtool tests: kf-rules.test.yml).
#
#   promtool check config deploy/prometheus/prometheus.yml
#
# Relative paths are relative to this file's folder: in deploy/compose.yaml this folder
# is /etc/prometheus and the site's certificates are mounted at /etc/prometheus/certs.
global:
  # The service works at 200 frames/s, but what operations act on (a silent stream,
  # an overload, a lost fiducial) lasts seconds: 5 s scrapes see it within seconds and
  # keep 17,280 samples a series a day.
  scrape_interval: 5s
  evaluation_interval: 5s

rule_files:
  - kf-rules.yml

scrape_configs:
  - job_name: kf-service
    # Over mutual TLS: the service serves /metrics with metrics.tls (its YAML) and
    # accepts only scrapers with a certificate of the site's CA (client_auth_required);
    # Prometheus presents certs/prometheus.pem (deploy/certs.sh CERTS prometheus).
    # Without metrics.tls, delete `scheme` and `tls_config` to scrape plain HTTP.
    scheme: https
    tls_config:
      ca_file: certs/ca.pem
      cert_file: certs/prometheus.pem
      key_file: certs/prometheus.key
      # The service's certificate is named for its identity (DNS:kf-service, made by
      # certs.sh), whatever address it is scraped at.
      server_name: kf-service
    static_configs:
      - targets: ["kf-service:9464"]

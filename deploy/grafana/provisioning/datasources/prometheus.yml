# Grafana datasource provisioning: the Prometheus of deploy/compose.yaml (service
# `prometheus`). The uid is what every panel of dashboards/kf-service.json names.
apiVersion: 1

datasources:
  - name: Prometheus
    uid: kf-prometheus
    type: prometheus
    access: proxy
    url: http://prometheus:9090
    isDefault: true
    editable: false
    jsonData:
      # prometheus.yml scrapes every 5 s: Grafana's $__rate_interval is built on it.
      timeInterval: 5s

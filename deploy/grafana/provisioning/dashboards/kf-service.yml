# Grafana dashboard provisioning: the dashboards in /var/lib/grafana/dashboards
# (deploy/grafana/dashboards, mounted read-only by deploy/compose.yaml).
apiVersion: 1

providers:
  - name: kf-service
    folder: kf-service
    type: file
    # Edits in the UI are not kept: the file in the repository is the dashboard.
    allowUiUpdates: false
    disableDeletion: true
    updateIntervalSeconds: 60
    options:
      path: /var/lib/grafana/dashboards

# An operating room's kf-service stack on one host: the Zenoh router, kf-service (a
# client of the router), Prometheus and Grafana; kf-record under the `record` profile.
#
#   deploy/certs.sh deploy/certs router kf-service prometheus recorder   (once per site)
#   (give each container's user its key: docs/deploy.md, "Running it with compose")
#   GRAFANA_ADMIN_PASSWORD=... docker compose -f deploy/compose.yaml up -d
#   docker compose -f deploy/compose.yaml --profile record up -d kf-record
#
# Trackers and navigation UIs run on their own hosts as clients of the router
# (deploy/zenoh/tracker.json5, ui.json5, with the router host's name in their endpoint
# and in the router's certificate: ROUTER_SANS). Paths are relative to this file.
# Needs Docker Compose v2.23.1 or later (`configs.content`).
name: kf-or

services:
  router:
    # The upstream router, the Zenoh version of pyproject.toml's eclipse-zenoh.
    image: eclipse/zenoh:1.10.2
    command: ["--config", "/etc/zenoh/router.json5"]
    # router.json5 names its certificates certs/..., relative to the working directory
    working_dir: /etc/zenoh
    volumes:
      - ./zenoh/router.json5:/etc/zenoh/router.json5:ro
      # only the router's own key: no container holds another identity's, nor the CA's
      - ${KF_CERTS:-./certs}/ca.pem:/etc/zenoh/certs/ca.pem:ro
      - ${KF_CERTS:-./certs}/router.pem:/etc/zenoh/certs/router.pem:ro
      - ${KF_CERTS:-./certs}/router.key:/etc/zenoh/certs/router.key:ro
    ports:
      # mutual TLS only: the trackers and UIs of the room connect here
      - "7447:7447"
    restart: unless-stopped

  kf-service:
    build:
      context: ..
      dockerfile: Dockerfile
    image: kf-service:0.1.0
    # A client of the router (service.json5 connects to tls/localhost:7447; the router
    # is `router` on this network, which its certificate names).
    command:
      - --config
      - /etc/kf/kf.yaml
      - --zenoh-config
      - /etc/kf/zenoh/service.json5
      - --connect
      - tls/router:7447
      - --instance
      - or-1
    configs:
      - source: kf-service-yaml
        target: /etc/kf/kf.yaml
    volumes:
      - ${KF_CERTS:-./certs}/ca.pem:/etc/kf/certs/ca.pem:ro
      - ${KF_CERTS:-./certs}/kf-service.pem:/etc/kf/certs/kf-service.pem:ro
      - ${KF_CERTS:-./certs}/kf-service.key:/etc/kf/certs/kf-service.key:ro
    environment:
      # the image's HEALTHCHECK, over the metrics' mutual TLS, with its own certificate
      KF_HEALTH_URL: https://127.0.0.1:9464/metrics
      KF_HEALTH_CA: certs/ca.pem
      KF_HEALTH_CERT: certs/kf-service.pem
      KF_HEALTH_KEY: certs/kf-service.key
    # No published port: Prometheus scrapes it on this network, and Zenoh reaches it
    # through the router.
    depends_on:
      - router
    restart: unless-stopped

  prometheus:
    image: prom/prometheus:v2.42.0
    command:
      - --config.file=/etc/prometheus/prometheus.yml
      - --storage.tsdb.path=/prometheus
      - --storage.tsdb.retention.time=30d
    volumes:
      - ./prometheus/prometheus.yml:/etc/prometheus/prometheus.yml:ro
      - ./prometheus/kf-rules.yml:/etc/prometheus/kf-rules.yml:ro
      - ${KF_CERTS:-./certs}/ca.pem:/etc/prometheus/certs/ca.pem:ro
      - ${KF_CERTS:-./certs}/prometheus.pem:/etc/prometheus/certs/prometheus.pem:ro
      - ${KF_CERTS:-./certs}/prometheus.key:/etc/prometheus/certs/prometheus.key:ro
      - prometheus-data:/prometheus
    ports:
      # its web UI has no login: this host only (Grafana is what people look at)
      - "127.0.0.1:9090:9090"
    depends_on:
      - kf-service
    restart: unless-stopped

  grafana:
    image: grafana/grafana-oss:11.3.0
    environment:
      # no default password: compose refuses to start without one
      GF_SECURITY_ADMIN_PASSWORD: ${GRAFANA_ADMIN_PASSWORD:?set GRAFANA_ADMIN_PASSWORD}
      GF_AUTH_ANONYMOUS_ENABLED: "false"
      GF_USERS_ALLOW_SIGN_UP: "false"
      # a hospital network: no calls home
      GF_ANALYTICS_REPORTING_ENABLED: "false"
      GF_ANALYTICS_CHECK_FOR_UPDATES: "false"
      GF_ANALYTICS_CHECK_FOR_PLUGIN_UPDATES: "false"
      GF_DASHBOARDS_DEFAULT_HOME_DASHBOARD_PATH: /var/lib/grafana/dashboards/kf-service.json
    volumes:
      - ./grafana/provisioning:/etc/grafana/provisioning:ro
      - ./grafana/dashboards:/var/lib/grafana/dashboards:ro
      - grafana-data:/var/lib/grafana
    ports:
      - "3000:3000"
    depends_on:
      - prometheus
    restart: unless-stopped

  kf-record:
    # docker compose --profile record up -d kf-record: a recording of the whole bus
    profiles: ["record"]
    image: kf-service:0.1.0
    entrypoint: ["kf-record"]
    command:
      - --out
      - /var/lib/kf/or.db
      - --zenoh-config
      - /etc/kf/zenoh/recorder.json5
      - --connect
      - tls/router:7447
    volumes:
      - ${KF_CERTS:-./certs}/ca.pem:/etc/kf/certs/ca.pem:ro
      - ${KF_CERTS:-./certs}/recorder.pem:/etc/kf/certs/recorder.pem:ro
      - ${KF_CERTS:-./certs}/recorder.key:/etc/kf/certs/recorder.key:ro
      - recordings:/var/lib/kf
    # the image's check fetches kf-service's /metrics, which kf-record does not serve
    healthcheck:
      disable: true
    depends_on:
      - router
    restart: unless-stopped

configs:
  kf-service-yaml:
    # deploy/or.yaml's defaults, and the metrics over mutual TLS (paths relative to
    # this file's place, /etc/kf): only Prometheus's certificate of the site's CA scrapes.
    content: |
      metrics:
        port: 9464
        tls:
          certfile: certs/kf-service.pem
          keyfile: certs/kf-service.key
          client_cafile: certs/ca.pem
          client_auth_required: true

volumes:
  prometheus-data:
  grafana-data:
  recordings:

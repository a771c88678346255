# kf-service: the filtering daemon. Build: docker build -t kf-service .
# Run:   docker run --network host kf-service  (own config: -v $PWD/deploy:/etc/kf:ro)
# In an operating room: deploy/compose.yaml runs it as a Zenoh client of the router,
# with deploy/zenoh/service.json5 and the site's certificates (docs/deploy.md).
#
# The base is pinned to an exact Python release and Debian release, so that a rebuild
# gets the same interpreter; bump it deliberately (and re-run CI).
FROM python:3.11.11-slim-bookworm

ENV PYTHONDONTWRITEBYTECODE=1 \
    PYTHONUNBUFFERED=1 \
    PIP_NO_CACHE_DIR=1 \
    PIP_DISABLE_PIP_VERSION_CHECK=1

# The service runs as kf (uid 10001); /var/lib/kf is where kf-record writes (a volume
# mounted there starts with this ownership).
RUN useradd --create-home --uid 10001 kf && mkdir -p /var/lib/kf && chown kf /var/lib/kf
WORKDIR /opt/kf-service
COPY pyproject.toml README.md ./
COPY service ./service
COPY clients ./clients
RUN pip install --no-cache-dir . && rm -rf /opt/kf-service/build
COPY deploy/or.yaml /etc/kf/or.yaml
# The Zenoh client files (service.json5 for the daemon, recorder.json5 for kf-record);
# their certificate paths are certs/..., relative to the working directory below, where
# compose mounts the site's certificates (/etc/kf/certs).
COPY deploy/zenoh/service.json5 deploy/zenoh/recorder.json5 /etc/kf/zenoh/
WORKDIR /etc/kf

USER 10001
# 9464: the Prometheus metrics, which the service always serves. No Zenoh port: in the
# operating room the service is a client of the router and listens on nothing; with
# --listen it does, and `docker run -p` publishes that port explicitly.
EXPOSE 9464
# Healthy while /metrics answers. KF_HEALTH_URL names the endpoint (default plain HTTP
# on 9464); with KF_HEALTH_CA set, the check speaks TLS and presents KF_HEALTH_CERT and
# KF_HEALTH_KEY (the service's own certificate, for metrics.tls with client auth). The
# server's name is not checked (127.0.0.1 is not on its certificate); its CA is.
HEALTHCHECK --interval=10s --timeout=5s --start-period=30s --retries=3 \
    CMD ["python", "-c", "import os,ssl,urllib.request as r;e=os.environ.get;c=ssl.create_default_context(cafile=e('KF_HEALTH_CA')) if e('KF_HEALTH_CA') else None;c and setattr(c,'check_hostname',False);c and c.load_cert_chain(e('KF_HEALTH_CERT'),e('KF_HEALTH_KEY'));r.urlopen(e('KF_HEALTH_URL','http://127.0.0.1:9464/metrics'),timeout=4,context=c).read(64)"]
ENTRYPOINT ["kf-service"]
CMD ["--config", "/etc/kf/or.yaml"]

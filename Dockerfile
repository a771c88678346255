# kf-service: the filtering daemon. Build: docker build -t kf-service .
# Run:   docker run --network host kf-service  (own config: -v $PWD/deploy:/etc/kf:ro)
FROM python:3.11-slim

ENV PYTHONDONTWRITEBYTECODE=1 \
    PYTHONUNBUFFERED=1 \
    PIP_NO_CACHE_DIR=1

RUN useradd --create-home --uid 10001 kf
WORKDIR /opt/kf-service
COPY pyproject.toml README.md ./
COPY service ./service
COPY clients ./clients
RUN pip install --no-cache-dir . && rm -rf /opt/kf-service/build
COPY deploy/or.yaml /etc/kf/or.yaml

USER 10001
# 9464: Prometheus metrics; 7447: Zenoh (when a listen endpoint is configured)
EXPOSE 9464 7447
ENTRYPOINT ["kf-service"]
CMD ["--config", "/etc/kf/or.yaml"]

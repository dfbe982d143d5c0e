# Prometheus for the podman swarm (podman.yaml): the robots' /metrics on the host's loopback
# (checked by `promtool check config` in the test command).
global:
  scrape_interval: 5s
  evaluation_interval: 15s
scrape_configs:
  - job_name: swarm-reid
    metrics_path: /metrics
    static_configs:
      - targets: ["127.0.0.1:9464", "127.0.0.1:9465", "127.0.0.1:9466", "127.0.0.1:9467"]

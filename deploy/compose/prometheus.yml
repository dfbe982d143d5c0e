# Prometheus for the compose swarm: every daemon's /metrics (checked by `promtool check config`
# in the test command).
global:
  scrape_interval: 5s
  evaluation_interval: 15s
scrape_configs:
  - job_name: swarm-reid
    metrics_path: /metrics
    static_configs:
      - targets: ["robot-0:9464", "robot-1:9464", "robot-2:9464", "robot-3:9464"]

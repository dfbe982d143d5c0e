apiVersion: 1
providers:
  - name: swarm-reid
    folder: Swarm-ReID
    type: file
    options:
      path: /var/lib/grafana/dashboards

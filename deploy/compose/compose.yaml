# A local swarm: one zenoh router, four robot daemons, the harness's world driving them, and
# Prometheus + Grafana, for Docker (podman.yaml is the same swarm for podman with no registry,
# started for real by deploy/smoke.sh). From the repository root:
#   docker compose -p swarm-reid -f deploy/compose/compose.yaml up --build
# Grafana: http://localhost:3000 (dashboard "Swarm-ReID"); Prometheus: http://localhost:9090.
# The daemons' settings must match the world's run (seed, radio, gallery): both use defaults
# here, and the node's peer time-out is the run's (1 s).

x-daemon: &daemon
  image: swarm-reid:latest
  restart: unless-stopped
  depends_on: [router]

x-daemon-env: &daemon-env
  SWARM_REID_ZENOH__LISTEN: '["tcp/0.0.0.0:7447"]'
  SWARM_REID_ZENOH__CONNECT: '["tcp/router:7447"]'
  SWARM_REID_METRICS_LISTEN: "0.0.0.0:9464"
  SWARM_REID_GATE__ENABLED: "true"
  SWARM_REID_GATE__SEED: "1"
  SWARM_REID_NODE__PEER_TIMEOUT_SECS: "1.0"

services:
  router:
    # The daemon in router mode (the swarm's own zenoh version; multicast scouting off).
    image: swarm-reid:latest
    entrypoint: ["swarm-reid-daemon", "router"]
    command: ["--listen", "tcp/0.0.0.0:7447"]
    ports: ["7447:7447"]

  robot-0:
    <<: *daemon
    build: { context: ../.., dockerfile: deploy/Dockerfile }
    environment: { <<: *daemon-env, SWARM_REID_ROBOT_ID: "0" }
    volumes: ["robot-0:/var/lib/swarm-reid"]
  robot-1:
    <<: *daemon
    environment: { <<: *daemon-env, SWARM_REID_ROBOT_ID: "1" }
    volumes: ["robot-1:/var/lib/swarm-reid"]
  robot-2:
    <<: *daemon
    environment: { <<: *daemon-env, SWARM_REID_ROBOT_ID: "2" }
    volumes: ["robot-2:/var/lib/swarm-reid"]
  robot-3:
    <<: *daemon
    environment: { <<: *daemon-env, SWARM_REID_ROBOT_ID: "3" }
    volumes: ["robot-3:/var/lib/swarm-reid"]

  world:
    image: swarm-reid:latest
    entrypoint: ["swarm-sim"]
    command: ["run", "--attach", "tcp/router:7447", "--robots", "4", "--people", "25", "--realtime"]
    depends_on: [robot-0, robot-1, robot-2, robot-3]
    restart: "no"

  prometheus:
    image: prom/prometheus:v2.53.0
    volumes: ["./prometheus.yml:/etc/prometheus/prometheus.yml:ro"]
    ports: ["9090:9090"]

  grafana:
    image: grafana/grafana:11.1.0
    environment:
      GF_AUTH_ANONYMOUS_ENABLED: "true"
      GF_AUTH_ANONYMOUS_ORG_ROLE: "Viewer"
    volumes:
      - "../grafana/provisioning:/etc/grafana/provisioning:ro"
      - "../grafana/dashboards:/var/lib/grafana/dashboards:ro"
    ports: ["3000:3000"]
    depends_on: [prometheus]

volumes:
  robot-0:
  robot-1:
  robot-2:
  robot-3:

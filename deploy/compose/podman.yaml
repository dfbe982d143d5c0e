# The compose swarm for podman on one machine with no registry and no bridge network (what
# deploy/smoke.sh starts): the images come from deploy/podman/image.sh, every service is on the
# host's network and listens on 127.0.0.1 only. compose.yaml is the same swarm for Docker, with
# a network of its own and Grafana. By hand, as root, from the repository root:
#   CONTAINERS_CONF=deploy/podman/containers.conf podman-compose -p swarm-reid-smoke \
#     -f deploy/compose/podman.yaml up -d
# Ports on 127.0.0.1: the router 7447, the robots' metrics 9464-9467, Prometheus 9090.

x-daemon: &daemon
  image: localhost/swarm-reid:latest
  network_mode: host
  restart: unless-stopped
  depends_on: [router]

x-daemon-env: &daemon-env
  SWARM_REID_ZENOH__LISTEN: '["tcp/127.0.0.1:0"]'
  SWARM_REID_ZENOH__CONNECT: '["tcp/127.0.0.1:7447"]'
  SWARM_REID_GATE__ENABLED: "true"
  SWARM_REID_GATE__SEED: "1"
  SWARM_REID_NODE__PEER_TIMEOUT_SECS: "1.0"

services:
  router:
    image: localhost/swarm-reid:latest
    network_mode: host
    entrypoint: ["/usr/local/bin/swarm-reid-daemon", "router"]
    command: ["--listen", "tcp/127.0.0.1:7447"]

  robot-0:
    <<: *daemon
    environment: { <<: *daemon-env, SWARM_REID_ROBOT_ID: "0", SWARM_REID_METRICS_LISTEN: "127.0.0.1:9464" }
    volumes: ["robot-0:/var/lib/swarm-reid"]
  robot-1:
    <<: *daemon
    environment: { <<: *daemon-env, SWARM_REID_ROBOT_ID: "1", SWARM_REID_METRICS_LISTEN: "127.0.0.1:9465" }
    volumes: ["robot-1:/var/lib/swarm-reid"]
  robot-2:
    <<: *daemon
    environment: { <<: *daemon-env, SWARM_REID_ROBOT_ID: "2", SWARM_REID_METRICS_LISTEN: "127.0.0.1:9466" }
    volumes: ["robot-2:/var/lib/swarm-reid"]
  robot-3:
    <<: *daemon
    environment: { <<: *daemon-env, SWARM_REID_ROBOT_ID: "3", SWARM_REID_METRICS_LISTEN: "127.0.0.1:9467" }
    volumes: ["robot-3:/var/lib/swarm-reid"]

  world:
    image: localhost/swarm-reid:latest
    network_mode: host
    entrypoint: ["/usr/local/bin/swarm-sim"]
    # 600 simulated seconds as fast as the swarm goes (compose.yaml's demo paces to real time):
    # the run withholds 1,000 queries first, and a shorter one leaves robots still initialising.
    command: ["run", "--attach", "tcp/127.0.0.1:7447", "--robots", "4", "--people", "25", "--duration", "600"]
    depends_on: [robot-0, robot-1, robot-2, robot-3]
    restart: "no"

  prometheus:
    image: localhost/swarm-reid-prometheus:latest
    network_mode: host
    command: ["--config.file=/etc/prometheus/prometheus.yml", "--storage.tsdb.path=/prometheus",
              "--web.listen-address=127.0.0.1:9090"]
    volumes: ["./prometheus-host.yml:/etc/prometheus/prometheus.yml:ro"]

volumes:
  robot-0:
  robot-1:
  robot-2:
  robot-3:

apiVersion: apps/v1
kind: Deployment
metadata:
  name: zenoh-router
spec:
  replicas: 1
  selector:
    matchLabels: { app: zenoh-router }
  template:
    metadata:
      labels: { app: zenoh-router }
    spec:
      containers:
        # The daemon's image in router mode: the swarm's own zenoh version, multicast off.
        - name: router
          image: swarm-reid
          command: ["swarm-reid-daemon", "router"]
          args: ["--listen", "tcp/0.0.0.0:7447"]
          ports:
            - { name: zenoh, containerPort: 7447 }
          readinessProbe:
            tcpSocket: { port: 7447 }
          resources:
            requests: { cpu: 100m, memory: 64Mi }
            limits: { memory: 256Mi }
---
apiVersion: v1
kind: Service
metadata:
  name: zenoh-router
spec:
  selector: { app: zenoh-router }
  ports:
    - { name: zenoh, port: 7447, targetPort: 7447 }

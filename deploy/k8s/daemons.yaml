# Robots as a StatefulSet: pod robot-N is robot N (its ordinal, from the pod-index label of
# Kubernetes >= 1.28), with its own volume for the gallery snapshot, so a rescheduled pod
# resumes its gallery.
apiVersion: v1
kind: Service
metadata:
  name: robot
spec:
  clusterIP: None
  selector: { app: swarm-reid-daemon }
  ports:
    - { name: zenoh, port: 7447 }
    - { name: metrics, port: 9464 }
---
apiVersion: apps/v1
kind: StatefulSet
metadata:
  name: robot
spec:
  serviceName: robot
  replicas: 4
  podManagementPolicy: Parallel
  selector:
    matchLabels: { app: swarm-reid-daemon }
  template:
    metadata:
      labels: { app: swarm-reid-daemon }
      annotations:
        prometheus.io/scrape: "true"
        prometheus.io/port: "9464"
        prometheus.io/path: /metrics
    spec:
      securityContext:
        runAsNonRoot: true
        runAsUser: 10001
        fsGroup: 10001
      terminationGracePeriodSeconds: 30
      containers:
        - name: daemon
          image: swarm-reid
          args: ["--config", "/etc/swarm-reid/robot.toml"]
          env:
            - name: SWARM_REID_ROBOT_ID
              valueFrom:
                fieldRef: { fieldPath: "metadata.labels['apps.kubernetes.io/pod-index']" }
            - { name: SWARM_REID_ZENOH__LISTEN, value: '["tcp/0.0.0.0:7447"]' }
            - { name: SWARM_REID_ZENOH__CONNECT, value: '["tcp/zenoh-router:7447"]' }
            - { name: SWARM_REID_METRICS_LISTEN, value: "0.0.0.0:9464" }
            - { name: SWARM_REID_SNAPSHOT_DIR, value: /var/lib/swarm-reid }
            - { name: SWARM_REID_LOG_FORMAT, value: json }
          ports:
            - { name: zenoh, containerPort: 7447 }
            - { name: metrics, containerPort: 9464 }
          livenessProbe:
            httpGet: { path: /healthz, port: metrics }
            periodSeconds: 10
          readinessProbe:
            httpGet: { path: /healthz, port: metrics }
          resources:
            requests: { cpu: 250m, memory: 128Mi }
            limits: { memory: 256Mi }
          securityContext:
            allowPrivilegeEscalation: false
            readOnlyRootFilesystem: true
            capabilities: { drop: [ALL] }
          volumeMounts:
            - { name: config, mountPath: /etc/swarm-reid, readOnly: true }
            - { name: snapshots, mountPath: /var/lib/swarm-reid }
      volumes:
        - name: config
          configMap: { name: swarm-reid-robot }
  volumeClaimTemplates:
    - metadata:
        name: snapshots
      spec:
        accessModes: [ReadWriteOnce]
        resources:
          requests: { storage: 1Gi }

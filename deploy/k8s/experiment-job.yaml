# The paper grid past one machine: 8 slices as an Indexed Job, each writing
# shard-I-of-8.json to a shared volume; then, once all are done:
#   swarm-sim experiment merge /results --out /results/merged
# (for example `kubectl -n swarm-reid exec` into any pod mounting the volume). Merged slices
# give exactly the outputs of one unsharded run (a test in the test command shows it).
apiVersion: batch/v1
kind: Job
metadata:
  name: experiment-paper
  namespace: swarm-reid
spec:
  completionMode: Indexed
  completions: 8
  parallelism: 8
  backoffLimit: 16
  template:
    spec:
      restartPolicy: OnFailure
      securityContext: { runAsNonRoot: true, runAsUser: 10001, fsGroup: 10001 }
      containers:
        - name: slice
          image: swarm-reid:latest
          command: ["/bin/sh", "-c"]
          args:
            - exec swarm-sim experiment --grid paper --seeds 3 --jobs 2
              --shard "$((JOB_COMPLETION_INDEX + 1))/8" --out /results
          resources:
            requests: { cpu: "2", memory: 2Gi }
          volumeMounts:
            - { name: results, mountPath: /results }
      volumes:
        - name: results
          persistentVolumeClaim: { claimName: experiment-results }
---
apiVersion: v1
kind: PersistentVolumeClaim
metadata:
  name: experiment-results
  namespace: swarm-reid
spec:
  accessModes: [ReadWriteMany]
  resources:
    requests: { storage: 1Gi }

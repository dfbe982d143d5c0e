# Swarm-ReID on Kubernetes: `kubectl apply -k deploy/k8s` (rendered by `kubectl kustomize` in
# the test command). Daemons are a StatefulSet (robot id = pod ordinal, a volume each for the
# gallery snapshots), the zenoh router a Deployment behind a Service; Prometheus finds the
# daemons by their scrape annotations. experiment-job.yaml (not listed here; apply it on its
# own) runs a grid as an Indexed Job.
apiVersion: kustomize.config.k8s.io/v1beta1
kind: Kustomization
namespace: swarm-reid
labels:
  - pairs:
      app.kubernetes.io/part-of: swarm-reid
resources:
  - namespace.yaml
  - router.yaml
  - daemons.yaml
configMapGenerator:
  - name: swarm-reid-robot
    files:
      - robot.toml
images:
  - name: swarm-reid
    newTag: latest

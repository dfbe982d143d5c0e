#!/usr/bin/env bash
# Build the images of the smoke swarm with buildah, from binaries built on this machine and the
# libraries `ldd` names: no registry, no base image.
#   deploy/podman/image.sh [TARGET_DIR]    (default: target/debug, the test build)
# - localhost/swarm-reid:latest: swarm-reid-daemon (robots and the router) and swarm-sim, run
#   as user 10001 like the Dockerfile's image. It carries no ONNX Runtime: daemons driven by the
#   world never load it (camera daemons need the Dockerfile's image and the models).
# - localhost/swarm-reid-prometheus:latest: this machine's Prometheus (Debian's package).
# No VOLUME, unlike the Dockerfile's image: the compose file names each robot's volume, and an
# image volume would leave an anonymous one behind for the router and the world at every run.
# Needs root (rootful podman and buildah); CONTAINERS_CONF should be deploy/podman/containers.conf.
set -euo pipefail
cd "$(dirname "$0")/../.."
bins=${1:-target/debug}
prometheus=$(command -v prometheus || true)
for f in "$bins/swarm-reid-daemon" "$bins/swarm-sim" "$prometheus"; do
    [ -x "$f" ] || { echo "image.sh: $f: not built or not installed" >&2; exit 1; }
done

# Copy executables and every shared library they load (with the loader) under root $1.
copy_with_libs() {
    local root=$1 dest=$2; shift 2
    mkdir -p "$root$dest"
    for exe in "$@"; do
        install -m 0755 "$exe" "$root$dest/"
        for lib in $(ldd "$exe" | grep -o '/[^ )]*'); do
            mkdir -p "$root$(dirname "$lib")"
            cp -L "$lib" "$root$lib"
        done
    done
}

# One image from scratch: $1 name, $2 a function that fills the root, then `buildah config` flags.
build() {
    local name=$1 fill=$2; shift 2
    local ctr mnt
    ctr=$(buildah from scratch)
    mnt=$(buildah mount "$ctr")
    mkdir -p "$mnt/etc" "$mnt/tmp" && chmod 1777 "$mnt/tmp"
    "$fill" "$mnt"
    buildah umount "$ctr" >/dev/null
    buildah config "$@" "$ctr"
    buildah commit --quiet --rm "$ctr" "localhost/$name:latest" >/dev/null
    echo "built localhost/$name:latest"
}

fill_swarm() {
    local root=$1
    copy_with_libs "$root" /usr/local/bin "$bins/swarm-reid-daemon" "$bins/swarm-sim"
    printf 'root:x:0:0::/root:/sbin/nologin\nswarm:x:10001:10001::/var/lib/swarm-reid:/sbin/nologin\n' > "$root/etc/passwd"
    printf 'root:x:0:\nswarm:x:10001:\n' > "$root/etc/group"
    mkdir -p "$root/etc/swarm-reid" "$root/var/lib/swarm-reid"
    chown 10001:10001 "$root/var/lib/swarm-reid"
    cp deploy/robot.toml "$root/etc/swarm-reid/robot.toml"
}

fill_prometheus() {
    local root=$1
    copy_with_libs "$root" /bin "$prometheus"
    mkdir -p "$root/prometheus" "$root/etc/prometheus"
}

build swarm-reid fill_swarm \
    --user 10001:10001 --workingdir /var/lib/swarm-reid \
    --env SWARM_REID_SNAPSHOT_DIR=/var/lib/swarm-reid --env SWARM_REID_METRICS_LISTEN=0.0.0.0:9464 \
    --port 7447 --port 9464 \
    --entrypoint '["/usr/local/bin/swarm-reid-daemon"]' --cmd '["--config", "/etc/swarm-reid/robot.toml"]'
build swarm-reid-prometheus fill_prometheus \
    --port 9090 --entrypoint '["/bin/prometheus"]' \
    --cmd '["--config.file=/etc/prometheus/prometheus.yml", "--storage.tsdb.path=/prometheus"]'

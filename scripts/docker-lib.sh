# Shared by scripts/check-container and scripts/check-debian-install (source it; needs
# bash with set -euo pipefail, root, and say/fail functions defined by the caller).
#
# A private Docker daemon as these machines allow it (/work/shared/notes/docker.md):
# Debian's docker.io, no iptables and no bridge (containers use the host's network or
# none), and the base image debian:bookworm-slim debootstrapped from this machine's
# Debian mirror, since no image registry is reachable. Storage is overlay2 where the
# kernel has it, else vfs, which copies the whole image for every layer and container
# (over a GB each with PoCL's clang): slow, but it works anywhere.
#
# BRASS_CI_DOCKER_DIR (default /var/lib/brass-ci-docker) keeps the daemon's images and
# layers (the base image included) between runs on one machine; BRASS_CI_DOCKER_STORAGE
# names the storage driver instead of trying overlay2 then vfs.

DOCKER_DIR="${BRASS_CI_DOCKER_DIR:-/var/lib/brass-ci-docker}"
DOCKER=/usr/bin/docker # Debian's docker.io client (another docker on PATH may talk to nothing)
BASE_IMAGE=debian:bookworm-slim
export DOCKER_HOST="unix://$DOCKER_DIR/docker.sock"
DOCKERD_PID=""
DOCKER_WORK=""

# docker_up WORKDIR: start dockerd (its log and exec root under WORKDIR), wait until it answers.
docker_up() {
  local work=$1 driver
  DOCKER_WORK=$work
  mkdir -p "$DOCKER_DIR/root"
  if [ -S "$DOCKER_DIR/docker.sock" ] && "$DOCKER" info >/dev/null 2>&1; then
    fail "a dockerd already answers on $DOCKER_DIR/docker.sock: another check is running"
  fi
  for driver in ${BRASS_CI_DOCKER_STORAGE:-overlay2 vfs}; do
    _dockerd_start "$work" "$driver" && return 0
    say "dockerd with $driver storage did not start:"
    tail -n 5 "$work/dockerd.log" >&2
    docker_down
  done
  fail "dockerd did not start (log: $work/dockerd.log)"
}

_dockerd_start() {
  local work=$1 driver=$2
  rm -f "$DOCKER_DIR/docker.sock" "$DOCKER_DIR/docker.pid"
  dockerd --iptables=false --ip-masq=false --bridge=none --storage-driver="$driver" \
    --data-root "$DOCKER_DIR/root" --exec-root "$work/exec" --pidfile "$DOCKER_DIR/docker.pid" \
    -H "$DOCKER_HOST" >"$work/dockerd.log" 2>&1 &
  DOCKERD_PID=$!
  for _ in $(seq 120); do
    if "$DOCKER" info >/dev/null 2>&1; then
      say "dockerd $DOCKERD_PID, storage $driver"
      return 0
    fi
    kill -0 "$DOCKERD_PID" 2>/dev/null || return 1
    sleep 0.5
  done
  return 1
}

# docker_down: stop the daemon started by docker_up (SIGTERM, then SIGKILL after 10 s),
# and unmount what it left under its exec root (the network namespace).
docker_down() {
  if [ -n "$DOCKERD_PID" ]; then
    kill "$DOCKERD_PID" 2>/dev/null || true
    for _ in $(seq 100); do kill -0 "$DOCKERD_PID" 2>/dev/null || break; sleep 0.1; done
    kill -9 "$DOCKERD_PID" 2>/dev/null || true
    DOCKERD_PID=""
  fi
  if [ -n "${DOCKER_WORK:-}" ]; then
    findmnt -rn -o TARGET | grep "^$DOCKER_WORK/exec/" | sort -r |
      while read -r m; do umount -l "$m" || true; done
  fi
}

# base_image WORKDIR: make debian:bookworm-slim once (debootstrap, about 200 MB); kept after.
base_image() {
  local work=$1 mirror
  if "$DOCKER" image inspect "$BASE_IMAGE" >/dev/null 2>&1; then
    say "$BASE_IMAGE cached: $("$DOCKER" image inspect -f '{{.Id}} {{.Created}}' "$BASE_IMAGE")"
    return 0
  fi
  # The first Debian mirror of this machine's apt sources (deb822 or one-line format).
  mirror=$({ cat /etc/apt/sources.list.d/*.sources /etc/apt/sources.list 2>/dev/null || true; } |
    grep -oE 'https?://[^ ]+/debian/?( |$)' | head -n 1 | tr -d ' ' || true)
  [ -n "$mirror" ] || fail "no Debian mirror in /etc/apt/sources*: cannot debootstrap $BASE_IMAGE"
  say "debootstrap --variant=minbase bookworm from $mirror"
  debootstrap --variant=minbase bookworm "$work/rootfs" "$mirror" >"$work/debootstrap.log" 2>&1 ||
    { tail -n 30 "$work/debootstrap.log" >&2; fail "debootstrap failed"; }
  tar -C "$work/rootfs" -c . | "$DOCKER" import - "$BASE_IMAGE" >/dev/null
  rm -rf "$work/rootfs"
}

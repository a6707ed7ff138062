#!/usr/bin/env bash
# Installs what `make test` / `make services` need and is missing: Debian packages and
# cached MinIO and toxiproxy server binaries (toxiproxy: the fault tests' network faults). Idempotent: a second run only checks. `--embedded` installs only
# what an embedded run (`make demo`, `dream run`) needs: no servers, no MinIO build.
set -euo pipefail

embedded=false
[ "${1:-}" = "--embedded" ] && embedded=true

MINIO_VERSION="${MINIO_VERSION:-v0.0.0-20260212201848-7aac2a2c5b7c}"
CACHE_DIR="${DREAM_CACHE_DIR:-$HOME/.cache/dream}"
MINIO_BIN="$CACHE_DIR/bin/minio-$MINIO_VERSION"
TOXIPROXY_VERSION="${TOXIPROXY_VERSION:-v2.11.0}"
TOXIPROXY_BIN="$CACHE_DIR/bin/toxiproxy-server-$TOXIPROXY_VERSION"

installed() { dpkg-query -W -f='${Status}' "$1" 2>/dev/null | grep -q "install ok installed"; }
need_pkgs=()
command -v ffmpeg >/dev/null 2>&1 || need_pkgs+=(ffmpeg)
installed libusb-1.0-0 || need_pkgs+=(libusb-1.0-0)
if ! $embedded; then
  command -v redis-server >/dev/null 2>&1 || need_pkgs+=(redis-server)
  ls /usr/lib/postgresql/*/bin/initdb >/dev/null 2>&1 || need_pkgs+=(postgresql)
  command -v docker-compose >/dev/null 2>&1 || need_pkgs+=(docker-compose)
  # The dashboard's browser test drives Debian's Chromium through its chromedriver.
  installed chromium || need_pkgs+=(chromium)
  installed chromium-driver || need_pkgs+=(chromium-driver)
fi

if [ ${#need_pkgs[@]} -gt 0 ]; then
  echo "install-deps: apt-get install ${need_pkgs[*]}" >&2
  SUDO=""
  [ "$(id -u)" = 0 ] || SUDO="sudo"
  log="${TMPDIR:-/tmp}/dream-apt.log"
  { $SUDO apt-get update -qq && DEBIAN_FRONTEND=noninteractive $SUDO apt-get install -y -qq \
      --no-install-recommends "${need_pkgs[@]}"; } > "$log" 2>&1 || { tail -30 "$log" >&2; exit 1; }
fi

if ! $embedded && [ ! -x "$MINIO_BIN" ]; then
  echo "install-deps: building MinIO $MINIO_VERSION from the Go module proxy (about 5 min, cached in $CACHE_DIR)" >&2
  mkdir -p "$CACHE_DIR/bin" "$CACHE_DIR/gobuild"
  GOBIN="$CACHE_DIR/gobuild" go install "github.com/minio/minio@$MINIO_VERSION" >&2
  mv "$CACHE_DIR/gobuild/minio" "$MINIO_BIN"
fi
if ! $embedded && [ ! -x "$TOXIPROXY_BIN" ]; then
  echo "install-deps: building toxiproxy $TOXIPROXY_VERSION from the Go module proxy (about 1 min, cached in $CACHE_DIR)" >&2
  mkdir -p "$CACHE_DIR/bin" "$CACHE_DIR/gobuild"
  GOBIN="$CACHE_DIR/gobuild" go install "github.com/Shopify/toxiproxy/v2/cmd/server@$TOXIPROXY_VERSION" >&2
  mv "$CACHE_DIR/gobuild/server" "$TOXIPROXY_BIN"
fi
echo "install-deps: ok" >&2

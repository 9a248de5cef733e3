#!/usr/bin/env bash
# What `make test` needs from the machine, checked before it spends 20
# minutes finding out: one line per missing thing, saying what it is and how
# to get it, and exit 1 if anything required is missing; warnings (disk, an
# older toolchain) do not fail. `make test` runs it first; `make doctor`
# alone. Only looks: it installs and starts nothing (.ci/run starts
# PostgreSQL and NATS; the setup_*.sh scripts install the rest).
set -uo pipefail
cd "$(dirname "$0")/.."

missing=0
found=()
miss() { echo "doctor: missing: $*"; missing=$((missing + 1)); }
warn() { echo "doctor: warning: $*"; }
have() { command -v "$1" >/dev/null 2>&1; }

# Rust: cargo, rustfmt and clippy (fmt-check, clippy, unit). Edition 2024
# and let chains need 1.88; CI and docker/Dockerfile use 1.95. clippy's
# version 0.1.N is Rust 1.N, read without running cargo or rustc.
rust_ok=1
have cargo || { miss "cargo: install the Rust toolchain (rustup; 1.95 as in docker/Dockerfile)"; rust_ok=0; }
if ! rustfmt --version >/dev/null 2>&1; then
  miss "rustfmt (make fmt-check): rustup component add rustfmt"
  rust_ok=0
fi
clippy="$(cargo-clippy --version 2>/dev/null)"
if [ -z "$clippy" ]; then
  miss "clippy (make clippy): rustup component add clippy"
  rust_ok=0
else
  minor="$(sed -n 's/^clippy 0\.1\.\([0-9]*\).*/\1/p' <<<"$clippy")"
  if [ -n "$minor" ] && [ "$minor" -lt 88 ]; then
    miss "Rust 1.88 or newer (found 1.$minor; the code uses edition 2024 and let chains): rustup update stable"
    rust_ok=0
  elif [ -n "$minor" ] && [ "$minor" -lt 95 ]; then
    warn "Rust 1.$minor: CI and docker/Dockerfile use 1.95; if a dependency refuses it, rustup update stable"
  fi
  [ "$rust_ok" = 1 ] && found+=("Rust 1.${minor:-?} (cargo, rustfmt, clippy)")
fi
# ring and mimalloc compile C; the fuzz targets link libFuzzer, compiled from C++.
if ! have cc || ! have c++; then
  miss "a C and C++ compiler (cc, c++: ring, mimalloc, libFuzzer for make fuzz-smoke): apt-get install g++"
fi

# Python: the reference environments (.venv, .venv-eval, .venv-deploy) and
# tools/setup_ort.sh's pip download. numpy 2.4 and check-jsonschema need 3.11.
if ! have python3; then
  miss "python3 (3.11 or newer): apt-get install python3 python3-venv python3-pip"
else
  py="$(python3 -c 'import sys; print("%d.%d.%d" % sys.version_info[:3])')"
  py_ok=1
  if ! python3 -c 'import sys; sys.exit(sys.version_info < (3, 11))'; then
    miss "Python 3.11 or newer (found $py; numpy 2.4 and check-jsonschema need it)"
    py_ok=0
  fi
  if ! python3 -c 'import venv, ensurepip' 2>/dev/null; then
    miss "python3 -m venv (the reference environments): apt-get install python3-venv"
    py_ok=0
  fi
  if ! python3 -m pip --version >/dev/null 2>&1; then
    miss "python3 -m pip (tools/setup_ort.sh downloads the ONNX Runtime wheel with it): apt-get install python3-pip"
    py_ok=0
  fi
  [ "$py_ok" = 1 ] && found+=("Python $py (venv, pip)")
fi

# PostgreSQL with trust auth: the store tests connect to the database `test`
# first, then create and drop a database of their own.
pg_url="${CYLINDTRACK_TEST_PG:-postgres://postgres@127.0.0.1:5432/test}"
pg_start="start it (pg_ctlcluster <version> main start; .ci/run does), or install it: apt-get install postgresql"
if have psql; then
  if out="$(PGCONNECT_TIMEOUT=3 psql "$pg_url" -w -Atc 'SELECT 1' 2>&1)"; then
    found+=("PostgreSQL ($pg_url)")
  elif grep -q 'database ".*" does not exist' <<<"$out"; then
    if [ -z "${CYLINDTRACK_TEST_PG:-}" ]; then
      miss "the PostgreSQL database test (the tests connect to it first): psql -h 127.0.0.1 -U postgres -c 'CREATE DATABASE test'"
    else
      miss "the database that CYLINDTRACK_TEST_PG names ($pg_url): create it on that server"
    fi
  elif grep -qi 'password' <<<"$out"; then
    miss "trust auth for the tests on PostgreSQL ($pg_url asks for a password): a 'host all all 127.0.0.1/32 trust' line in pg_hba.conf, then reload"
  else
    miss "PostgreSQL answering at $pg_url ($(head -n 1 <<<"$out")): $pg_start"
  fi
elif (exec 3<>/dev/tcp/127.0.0.1/5432) 2>/dev/null; then
  warn "something answers on 127.0.0.1:5432, but without psql the database test cannot be checked: apt-get install postgresql-client"
else
  miss "PostgreSQL on 127.0.0.1:5432 (the store tests): $pg_start"
fi

# NATS with JetStream: tests/events_nats.rs publishes to it. The server's
# first line is INFO {...}, which says "jetstream":true when it is on.
nats_start="nats-server -a 127.0.0.1 -p 4222 -js -sd /var/lib/nats-server (apt-get install nats-server; .ci/run starts it)"
info="$(timeout 5 bash -c 'exec 3<>/dev/tcp/127.0.0.1/4222 && IFS= read -r -t 3 line <&3 && printf "%s" "$line"' 2>/dev/null)"
if [ -z "$info" ]; then
  miss "NATS with JetStream on 127.0.0.1:4222 (tests/events_nats.rs): $nats_start"
elif ! grep -q '"jetstream":true' <<<"$info"; then
  miss "JetStream on the NATS server at 127.0.0.1:4222 (it answers without it): restart it with -js: $nats_start"
else
  found+=("NATS $(sed -n 's/.*"version":"\([^"]*\)".*/\1/p' <<<"$info") with JetStream")
fi

# Node.js 20+ and npm: tools/setup_browser.sh installs playwright-core with
# npm, and the browser test runs it with node.
if ! have node || ! have npm; then
  miss "Node.js 20 or newer and npm (tools/setup_browser.sh, the browser test): apt-get install nodejs npm"
else
  node_major="$(node -p 'process.versions.node.split(".")[0]')"
  if [ "$node_major" -lt 20 ]; then
    miss "Node.js 20 or newer (found $(node --version); playwright-core 1.66 needs it)"
  else
    found+=("Node.js $(node --version) and npm $(npm --version)")
  fi
fi

# Chromium for the browser test, which tools/setup_browser.sh installs with
# apt (chromium, chromium-driver and ~25 dependencies, ~440 MB): root or
# passwordless sudo, unless it is already there.
if [ -x /usr/bin/chromium ]; then
  found+=("Chromium")
elif [ "$(id -u)" -eq 0 ]; then
  found+=("root for apt (Chromium, ~440 MB, comes with make browser-env)")
elif have sudo && sudo -n true 2>/dev/null; then
  found+=("passwordless sudo for apt (Chromium, ~440 MB, comes with make browser-env)")
else
  miss "/usr/bin/chromium, and apt-get needs root to install it: sudo apt-get install --no-install-recommends chromium chromium-driver (~440 MB), or run make test as root"
fi

# Smaller tools the tests and checks call.
for tool in "curl:curl (tests/service_tls.rs):curl" \
            "openssl:openssl (tools/make_test_certs.sh, tools/check_deploy.py):openssl" \
            "dash:dash (tools/check_deploy.py runs shell health checks in the image's /bin/sh):dash" \
            "unshare:unshare (tools/check_deploy.py's private network namespace):util-linux"; do
  IFS=: read -r name what package <<<"$tool"
  have "$name" || miss "$what: apt-get install $package"
done

# Disk: target/ ~19 GB (the release binary 1.7 GB of it), fuzz/target 1.7 GB, the virtual environments ~1.3 GB,
# Chromium ~0.4 GB. Only counted when the free space looks short.
need_kb=$((22 * 1024 * 1024))
free_kb="$(df -Pk . | awk 'NR == 2 { print $4 }')"
if [ "$free_kb" -lt "$need_kb" ]; then
  have_kb="$(du -skc target fuzz/target .venv .venv-eval .venv-deploy 2>/dev/null | awk 'END { print $1 }')"
  if [ "$((free_kb + ${have_kb:-0}))" -lt "$need_kb" ]; then
    warn "$((free_kb / 1024 / 1024)) GB free here, and make test needs ~22 GB in all (target/ ~19 GB, fuzz/target 1.7 GB, venvs ~1.3 GB); $((${have_kb:-0} / 1024 / 1024)) GB of it is built already"
  fi
fi

if [ "$missing" -gt 0 ]; then
  echo "doctor: $missing missing; make test would fail on them (README, Prerequisites)"
  exit 1
fi
found+=("$((free_kb / 1024 / 1024)) GB free")
summary="$(printf '%s; ' "${found[@]}")"
echo "doctor: OK: ${summary%; }"

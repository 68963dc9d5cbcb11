#!/usr/bin/env bash
# Prepare this machine for andon: Mesa's EGL for headless OpenGL when it is missing
# (Debian packages, needs root; on bookworm the faster Mesa of its backports), then a
# virtual environment in .venv holding andon and its test tools. `--test` also installs
# what the tests drive for real: Chromium for the operator-page tests, redis-server for the
# shared-store tests, nginx and systemd for the deploy/ checks (none of them is started as
# a service here; the tests start their own).
# Safe to run again: it only does what is missing.
set -euo pipefail
cd "$(dirname "$0")/.."

debian=(libegl1 libegl-mesa0 libgl1 libgl1-mesa-dri libgles2)
if [ "${1:-}" = "--test" ]; then
    # what the tests drive for real: a browser for the operator page, Redis for the shared
    # store, nginx and systemd-analyze to validate deploy/
    debian+=(chromium redis-server nginx systemd)
fi
apt_missing=()
for pkg in "${debian[@]}"; do
    dpkg-query -W -f='${Status}' "$pkg" 2>/dev/null | grep -q "install ok installed" || apt_missing+=("$pkg")
done
python=${PYTHON:-python3}
if ! "$python" -c 'import sys, venv, ensurepip; sys.exit(sys.version_info < (3, 11))' 2>/dev/null; then
    apt_missing+=(python3 python3-venv python3-dev)
fi
if [ ${#apt_missing[@]} -gt 0 ]; then
    if [ "$(id -u)" -ne 0 ]; then
        echo "setup: missing Debian packages ${apt_missing[*]}; run as root or install them" >&2
        exit 1
    fi
    echo "setup: installing ${apt_missing[*]}" >&2
    export DEBIAN_FRONTEND=noninteractive
    apt-get update -qq
    apt-get install -y -qq --no-install-recommends "${apt_missing[@]}" >/dev/null
fi

# Mesa's llvmpipe from bookworm-backports (25.0) on Debian bookworm, whose own is 22.3: on
# two cores it renders the demo's moving stereo frames ≈ 30 % and its still ones ≈ 10 %
# faster, to the same output (docs/benchmarks.md). Where backports cannot be reached the
# stock Mesa stays: every test passes on both.
mesa_version=$(dpkg-query -W -f='${Version}' libgl1-mesa-dri 2>/dev/null || true)
codename=$(. /etc/os-release 2>/dev/null && echo "${VERSION_CODENAME:-}")
if [ "$codename" = bookworm ] && ! dpkg --compare-versions "${mesa_version:-0}" ge 25; then
    if [ "$(id -u)" -ne 0 ]; then
        echo "setup: Mesa ${mesa_version:-none} is slower than bookworm-backports' 25.0; run as root to upgrade" >&2
    else
        echo "setup: installing Mesa's EGL and llvmpipe from bookworm-backports" >&2
        export DEBIAN_FRONTEND=noninteractive
        list=/etc/apt/sources.list.d/andon-bookworm-backports.sources
        [ -e "$list" ] || printf '%s\n' "Types: deb" "URIs: http://deb.debian.org/debian" \
            "Suites: bookworm-backports" "Components: main" \
            "Signed-By: /usr/share/keyrings/debian-archive-keyring.gpg" > "$list"
        if ! { apt-get update -qq &&
            apt-get install -y -qq --no-install-recommends -t bookworm-backports \
                libegl-mesa0 libgl1-mesa-dri libglx-mesa0 libgbm1 >/dev/null; }; then
            echo "setup: bookworm-backports unreachable; keeping Mesa ${mesa_version:-as installed}" >&2
        fi
    fi
fi

stamp=.venv/.andon-installed
want=$(sha256sum pyproject.toml | cut -d' ' -f1)
if [ ! -x .venv/bin/python ] || [ "$(cat "$stamp" 2>/dev/null)" != "$want" ]; then
    echo "setup: creating .venv and installing andon with its test tools" >&2
    "$python" -m venv .venv
    .venv/bin/python -m pip install -q --upgrade pip
    .venv/bin/python -m pip install -q -e '.[test]'
    echo "$want" > "$stamp"
fi

#!/usr/bin/env bash
# Installs everything the testbed needs on a fresh Debian machine (as root) or into
# the active Python environment: system tools first, then the package and its extras.
set -euo pipefail
cd "$(dirname "$0")"
if command -v apt-get >/dev/null 2>&1 && [ "$(id -u)" = "0" ]; then
    # tshark reads the links' pcap files in the tests; headless chromium renders `ldt report` in them
    missing=""
    command -v tshark >/dev/null 2>&1 || missing="$missing tshark"
    command -v chromium >/dev/null 2>&1 || missing="$missing chromium"
    if [ -n "$missing" ]; then
        export DEBIAN_FRONTEND=noninteractive
        apt-get update -qq
        apt-get install -y -qq --no-install-recommends $missing >/dev/null
    fi
fi
python3 -m pip install --quiet -e ".[dev]"

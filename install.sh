#!/usr/bin/env bash
# Installs everything the testbed needs on a fresh Debian machine (as root) or into
# the active Python environment: system tools first, then the package and its extras.
set -euo pipefail
cd "$(dirname "$0")"
if command -v apt-get >/dev/null 2>&1 && [ "$(id -u)" = "0" ]; then
    # tshark reads the links' pcap files in the tests; headless chromium renders `ldt report` in them;
    # stress-ng is the busy-host load of `ldt link bench` (one CPU worker per core); iperf3 is the
    # unmodified TCP transfer of `ldt link bench --mode shell` (the shaped rate through a link shell)
    missing=""
    command -v tshark >/dev/null 2>&1 || missing="$missing tshark"
    command -v chromium >/dev/null 2>&1 || missing="$missing chromium"
    command -v stress-ng >/dev/null 2>&1 || missing="$missing stress-ng"
    command -v iperf3 >/dev/null 2>&1 || missing="$missing iperf3"
    # a C compiler and the Python headers build the UDP/TCP relays' compiled release thread
    # (testbed/net/fast/_release.c, setup.py); without them the relays use their Python release path
    command -v gcc >/dev/null 2>&1 || missing="$missing gcc"
    python3 -c 'import os, sysconfig, sys; sys.exit(not os.path.exists(os.path.join(sysconfig.get_paths()["include"], "Python.h")))' \
        || missing="$missing python3-dev"
    if [ -n "$missing" ]; then
        export DEBIAN_FRONTEND=noninteractive
        apt-get update -qq
        apt-get install -y -qq --no-install-recommends $missing >/dev/null
    fi
fi
# setuptools >= 70.1 builds wheels without the separate `wheel` package; the packaging test
# (tests/test_packaging.py) builds one offline with the environment's own setuptools
python3 -m pip install --quiet "setuptools>=70.1"
# every extra (testbed/extras.py: the twin, the agents, whole runs) and the tests' tools; torch is pinned
# to its CPU build in pyproject.toml. The core alone (links, KPI, reports) is `pip install .`
python3 -m pip install --quiet -e ".[all,dev]"
# the relays' compiled release thread is optional at build time: say so when it is missing
python3 -c 'from testbed.net.fast import UNAVAILABLE; UNAVAILABLE and print("note: compiled release path", UNAVAILABLE, "- the relays use the Python one")'

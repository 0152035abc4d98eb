#!/usr/bin/env bash
# One command installs the rig (README, "Install, test, run"): the system tools that some tests
# use, where this machine allows it (root and apt-get), then the Python package with its dev extras.
# Without them the tests that need a tool skip and say why; nothing else depends on them.
set -euo pipefail
cd "$(dirname "$0")"

# Debian package -> what needs it
SYSTEM_PACKAGES=(
  chromium   # headless screenshots of the report page (tests/rig/test_report.py)
  gpsd       # the field's GNSS daemon reads the rig's NMEA (tests/gnss/test_gpsd_reads_the_rig_stream.py)
  user-mode-linux  # a Linux kernel as a process, with SocketCAN vcan0 (`rig vcan-run`): the `-m vcan` tests run
                   # in it (tests/transport/test_socketcan_in_uml.py), as the host kernel may lack SocketCAN
  kmod       # insmod loads that kernel's CAN modules inside it (tests/transport/test_socketcan_in_uml.py)
  can-utils  # candump listens on vcan0 beside the rig inside that kernel (tests/transport/test_socketcan_in_uml.py)
)

missing=()
for pkg in "${SYSTEM_PACKAGES[@]}"; do
  dpkg-query -W -f='${Status}' "$pkg" 2>/dev/null | grep -q "ok installed" || missing+=("$pkg")
done
if [ "${#missing[@]}" -eq 0 ]; then
  echo "system packages: all there (${SYSTEM_PACKAGES[*]})"
elif [ "$(id -u)" = 0 ] && command -v apt-get >/dev/null; then
  echo "system packages: installing ${missing[*]}"
  if ! { apt-get update -qq && DEBIAN_FRONTEND=noninteractive apt-get install -y -qq --no-install-recommends "${missing[@]}"; }; then
    echo "warning: could not install ${missing[*]}; the tests that need them will skip" >&2
  fi
else
  echo "system packages: not root or no apt-get; skipping ${missing[*]} (the tests that need them skip)"
fi

python -m pip install -e '.[dev]'

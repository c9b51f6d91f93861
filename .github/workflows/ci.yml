# The project's CI on GitHub-hosted Ubuntu runners: the whole test suite, then the vcan
# tier (the SocketCAN tests, pytest -m vcan) through .ci/vcan. Where the runner's kernel
# ships the vcan module (linux-modules-extra-$(uname -r)), vcan0/vcan1 come up natively;
# where it does not, .ci/vcan boots Debian's user-mode Linux with the CAN modules instead.
name: ci
on:
  push:
  pull_request:
jobs:
  test:
    runs-on: ubuntu-latest
    timeout-minutes: 40
    steps:
      - uses: actions/checkout@v4
      - uses: actions/setup-python@v5
        with:
          python-version: "3.11"
      - name: SocketCAN (native vcan where the kernel has it)
        run: |
          sudo apt-get update -qq
          sudo apt-get install -y -qq can-utils iproute2 kmod
          if sudo apt-get install -y -qq "linux-modules-extra-$(uname -r)" && sudo modprobe vcan; then
            sudo modprobe can-gw && sudo modprobe slcan
            for dev in vcan0 vcan1; do
              sudo ip link add dev "$dev" type vcan && sudo ip link set up "$dev"
            done
            ip -br link show type vcan
          else
            echo "::warning::no vcan module for kernel $(uname -r): .ci/vcan uses user-mode Linux"
            sudo apt-get install -y -qq user-mode-linux
          fi
      - name: Tests and the vcan tier
        run: bash .ci/run

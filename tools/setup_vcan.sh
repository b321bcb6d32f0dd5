#!/bin/sh
# Create the virtual CAN interface vcan0 on a Linux box whose kernel has CONFIG_CAN/CONFIG_CAN_VCAN
# (this development machine's kernel has neither: use --bus udp_multicast or auto there).
# Run as root. Idempotent.
set -eu
modprobe vcan
ip link show vcan0 >/dev/null 2>&1 || ip link add dev vcan0 type vcan
ip link set up vcan0
ip -details link show vcan0

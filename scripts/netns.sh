#!/usr/bin/env bash
# Two computers on one machine, as a lab has them: a rig computer and a control computer, each a
# network namespace of its own, joined by a veth pair on a private /24 (needs root: ip netns).
#
#   scripts/netns.sh up TAG N          namespaces pam-rig-TAG (10.231.N.1) and pam-ctl-TAG (10.231.N.2),
#                                      veth pvr-TAG <-> pvc-TAG, loopback up in both (N: 1..254)
#   scripts/netns.sh degrade TAG RATE BURST LATENCY
#                                      tbf rate limiting on both ends of the link (tc-tbf(8) units,
#                                      e.g. 2mbit 4kb 20ms): queueing delay, and drops past LATENCY
#   scripts/netns.sh clear TAG         the link back to its default queue
#   scripts/netns.sh down TAG          every process in both namespaces stopped (SIGTERM, then SIGKILL
#                                      after 3 s), both namespaces and the veth pair removed
#   scripts/netns.sh exists TAG        exit 0 while either namespace or the veth exists
#
# Run a command on one computer: ip netns exec pam-rig-TAG CMD ...  (docs/two-computers.md).
# `down` is idempotent and removes what a failed `up` left.
set -uo pipefail

die() { echo "netns.sh: $*" >&2; exit 2; }
[ $# -ge 2 ] || die "usage: netns.sh up|degrade|clear|down|exists TAG [...]"
cmd=$1 tag=$2
[[ "$tag" =~ ^[a-z0-9]{1,10}$ ]] || die "TAG must be 1-10 of [a-z0-9] (interface names are at most 15 characters)"
rig="pam-rig-$tag" ctl="pam-ctl-$tag" vr="pvr-$tag" vc="pvc-$tag"

ns_pids() { ip netns pids "$1" 2>/dev/null; }

stop_ns_processes() {
  local ns=$1 pids
  pids=$(ns_pids "$ns")
  [ -n "$pids" ] || return 0
  kill -TERM $pids 2>/dev/null
  for _ in $(seq 30); do
    [ -n "$(ns_pids "$ns")" ] || return 0
    sleep 0.1
  done
  pids=$(ns_pids "$ns")
  [ -n "$pids" ] && kill -KILL $pids 2>/dev/null
  for _ in $(seq 30); do
    [ -n "$(ns_pids "$ns")" ] || return 0
    sleep 0.1
  done
  echo "netns.sh: processes still in $ns: $(ns_pids "$ns" | tr '\n' ' ')" >&2
  return 1
}

down() {
  local rc=0 ns
  for ns in "$rig" "$ctl"; do
    if ip netns list | grep -qw "^$ns"; then
      stop_ns_processes "$ns" || rc=1
      ip netns del "$ns" || rc=1
    fi
  done
  ip link show "$vr" >/dev/null 2>&1 && { ip link del "$vr" || rc=1; }   # left in the root namespace by a failed up
  ip link show "$vc" >/dev/null 2>&1 && { ip link del "$vc" || rc=1; }
  return $rc
}

case "$cmd" in
  up)
    [ $# -eq 3 ] && [[ "$3" =~ ^[0-9]+$ ]] && [ "$3" -ge 1 ] && [ "$3" -le 254 ] || die "usage: netns.sh up TAG N (N: 1..254)"
    net="10.231.$3"
    set -e
    trap 'echo "netns.sh: up failed; removing what it made" >&2; down' ERR
    ip netns add "$rig"
    ip netns add "$ctl"
    ip link add "$vr" type veth peer name "$vc"
    ip link set "$vr" netns "$rig"
    ip link set "$vc" netns "$ctl"
    ip -n "$rig" addr add "$net.1/24" dev "$vr"
    ip -n "$ctl" addr add "$net.2/24" dev "$vc"
    for ns in "$rig" "$ctl"; do ip -n "$ns" link set lo up; done
    ip -n "$rig" link set "$vr" up
    ip -n "$ctl" link set "$vc" up
    echo "rig $rig $net.1 $vr"
    echo "ctl $ctl $net.2 $vc"
    ;;
  degrade)
    [ $# -eq 5 ] || die "usage: netns.sh degrade TAG RATE BURST LATENCY"
    ip -n "$rig" link show "$vr" >/dev/null 2>&1 || die "no link $vr in $rig (netns.sh up first)"
    tc -n "$rig" qdisc replace dev "$vr" root tbf rate "$3" burst "$4" latency "$5" || exit 1
    tc -n "$ctl" qdisc replace dev "$vc" root tbf rate "$3" burst "$4" latency "$5" || exit 1
    ;;
  clear)
    tc -n "$rig" qdisc del dev "$vr" root 2>/dev/null
    tc -n "$ctl" qdisc del dev "$vc" root 2>/dev/null
    exit 0
    ;;
  down)
    down
    ;;
  exists)
    ip netns list | grep -qw -e "^$rig" -e "^$ctl" || ip link show "$vr" >/dev/null 2>&1 || ip link show "$vc" >/dev/null 2>&1
    ;;
  *)
    die "unknown command $cmd (up, degrade, clear, down, exists)"
    ;;
esac

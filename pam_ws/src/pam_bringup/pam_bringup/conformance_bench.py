"""pam_conformance_bench: pam_conformance on the simulator with a rig's thresholds (the tool's
defaults: 5 % rate, 2 % of periods lost, 2 ms jitter p99), and the bare platform's floor
(pam_bringup.floor) at the same rate beside it in the same run: the timing rows are figures of
the host, which the test suite does not assert (tests/test_conformance.py says why).

    pam_conformance_bench [--rate-hz 1000] [--duration 2] [--priority 50] [--floor-s 10]

Prints the conformance table, the floor's on-time share and jitter, and the host; exit code is
pam_conformance's (0: every row passed); the logs stay in a new temporary folder, named.
"""
from __future__ import annotations

import argparse
import json
import os
import sys
import tempfile

from pam_bringup.floor import run_floor
from pam_bringup.processes import NodeProcess, ros_args, stop_all
from pam_bringup.results_log import host
from pam_ros.isolation import claim_domain, isolated_env


def conformance_on_simulator(rate_hz: float, duration_s: float, priority: int, out_dir: str) -> tuple[int, dict, str]:
    """plant_node (backend sim) and pam_conformance on a domain of their own: (exit code, report, table)."""
    claim = claim_domain()
    env = isolated_env(claim.domain_id, dict(os.environ))
    report = os.path.join(out_dir, "conformance.json")
    procs = []
    try:
        procs.append(NodeProcess("pam_plant", "plant_node",
                                 ros_args(params={"rate_hz": float(rate_hz), "realtime_priority": priority}),
                                 env=env, log_path=os.path.join(out_dir, "plant_node.log")))
        check = NodeProcess("pam_conformance", "pam_conformance",
                            ["--json", report, "--rate-hz", str(rate_hz), "--duration", str(duration_s),
                             "--realtime-priority", str(priority)],
                            env=env, log_path=os.path.join(out_dir, "conformance.log"))
        procs.append(check)
        code = check.proc.wait(timeout=180)
    finally:
        stop_all(procs)
        claim.release()
    with open(report) as fh:
        return code, json.load(fh), check.log_text()


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog="pam_conformance_bench", description=__doc__.split("\n\n")[0])
    ap.add_argument("--rate-hz", type=float, default=1000.0)
    ap.add_argument("--duration", type=float, default=2.0, help="seconds of state stream for the timing rows")
    ap.add_argument("--priority", type=int, default=50, help="SCHED_FIFO priority of every process (0: none)")
    ap.add_argument("--floor-s", type=float, default=10.0, help="seconds of the floor loop")
    a = ap.parse_args(argv)
    if not (a.rate_hz > 0 and a.duration > 0 and a.floor_s > 0 and 0 <= a.priority <= 99):
        ap.error("--rate-hz, --duration and --floor-s must be > 0, --priority in [0, 99]")
    out = tempfile.mkdtemp(prefix="pam_conformance_bench_")
    code, _, table = conformance_on_simulator(a.rate_hz, a.duration, a.priority, out)
    print(table.rstrip())
    floor = run_floor(rate_hz=a.rate_hz, duration_s=a.floor_s, priority=a.priority, placement="spread",
                      log_dir=os.path.join(out, "floor"))
    print(f"floor (two bare rclpy processes, {a.rate_hz:g} Hz, {a.floor_s:g} s): on time {floor['on_time']:.2%}, "
          f"period jitter p99 {floor['period_jitter_p99_ms']:.3f} ms, latency p99 {floor['latency_p99_ms']:.3f} ms")
    print(f"host: {host()}; logs: {out}")
    return code


if __name__ == "__main__":
    sys.exit(main())

"""pam_modbus_bench: the loop rate the Modbus TCP path sustains on this host, beside the floor.

    pam_modbus_bench [--rates 250,500,750,1000,2000] [--duration-s 10] [--floor-s 10] [--rt-priority 50]
                     [--timeout-s 0.005] [--on-time 0.99] [--trial-T 2] [--no-floor] [--no-trial]

1. **The Modbus path** at each rate: pam_modbus_sim in a process of its own (the simulated joint
   behind the register map on pymodbus's server, 127.0.0.1) and, in this process, the backend doing
   what plant_node does every period: read the state (one read of the input registers), write both
   valves (one write of the holding registers), on the period grid.  Per period: the round trip
   (read + write) p50 / p99 / max, and on time = the period's read and write done before the next
   period's tick (a period whose tick came after its end is missed, as the plant side counts it).
   Sustained: the highest rate whose on-time share is at least ``--on-time``.
2. **The floor** at each rate (pam_bringup.floor: two bare rclpy processes, no device; its on-time
   share and latency tick -> answer), in the same run: what the host gives any loop.
3. **Realtime trials**, from the highest rate the path alone sustains down, until one runs with at
   least ``--on-time`` of its periods on time (the plant's loop figures): pam_modbus_sim + plant_node
   (``backend:=modbus_tcp``) + reference_node + ilc_node by ``pam_experiment --plant external``, its J
   and loop figures against pam_offline's trial on the same reset draw and dt.  That rate is the one
   the Modbus path sustains through plant_node (whose period also holds the node's own work).

The figures are the host's: on a machine shared with other work read them as such.
"""
from __future__ import annotations

import argparse
import json
import os
import re
import subprocess
import sys
import tempfile
import time

import numpy as np

from pam_bringup.processes import NodeProcess, executable, ros_args, stop_all
from pam_core.loop_stats import p99
from pam_hardware.backend import DeviceError
from pam_modbus.backend import ModbusTcpBackend

SERVING = re.compile(r"serving the register map on [^:]+:(\d+) ")
SPIN_S = 3e-4                # the last part of a wait is spun, not slept (time.sleep overshoots)


def start_sim(log_path: str, *args, env: dict | None = None) -> tuple[NodeProcess, int]:
    """pam_modbus_sim on a free port of 127.0.0.1 with ``args``: (its process, the port)."""
    proc = NodeProcess("pam_modbus", "pam_modbus_sim", ["--port", "0", *args], env=env, log_path=log_path)
    deadline = time.monotonic() + 30.0
    while True:
        m = SERVING.search(proc.log_text())
        if m:
            return proc, int(m.group(1))
        if not proc.alive() or time.monotonic() > deadline:
            proc.stop()
            raise RuntimeError(f"pam_modbus_sim did not come up: {proc.log_text()[-500:]}")
        time.sleep(0.02)


def _wait_until(t: float) -> None:
    left = t - time.perf_counter()
    if left > SPIN_S:
        time.sleep(left - SPIN_S)
    while time.perf_counter() < t:
        pass


def modbus_loop(backend: ModbusTcpBackend, rate_hz: float, duration_s: float) -> dict:
    """The plant's per-period device work (read state, write valves) on the grid for ``duration_s``."""
    dt, n = 1.0 / rate_hz, int(round(duration_s * rate_hz))
    rt = np.full(n, np.nan)
    on_time = errors = missed = 0
    start = time.perf_counter() + 0.05
    for i in range(n):
        tick = start + i * dt
        _wait_until(tick)
        t0 = time.perf_counter()
        if t0 >= tick + dt:             # its whole period passed before it could start
            missed += 1
            continue
        try:
            backend.read_state()
            backend.write_valves(backend.preload_v, backend.preload_v)
        except DeviceError:
            errors += 1
            continue
        t1 = time.perf_counter()
        rt[i] = t1 - t0
        on_time += t1 < tick + dt       # done before the next period's tick
    done = rt[np.isfinite(rt)] * 1e3
    none = float("nan")
    return {"rate_hz": rate_hz, "periods": n, "on_time": on_time / n, "missed": missed, "device_errors": errors,
            "rt_p50_ms": float(np.median(done)) if len(done) else none, "rt_p99_ms": p99(done) if len(done) else none,
            "rt_max_ms": float(done.max()) if len(done) else none}


def loop_over_modbus(rates, duration_s: float, timeout_s: float, priority: int, log_dir: str) -> list[dict]:
    """modbus_loop at each rate against one pam_modbus_sim process (SCHED_FIFO ``priority`` for both)."""
    sim_args = ["--realtime-priority", str(priority)] if priority else []
    proc, port = start_sim(os.path.join(log_dir, "modbus_sim.log"), *sim_args)
    try:
        if priority:
            try:
                os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(priority))
            except OSError as exc:
                print(f"pam_modbus_bench: realtime priority not applied: {exc}", flush=True)
        backend = ModbusTcpBackend("127.0.0.1", port, timeout_s=timeout_s)
        backend.open()
        backend.home(0.7, 2.0)
        try:
            return [modbus_loop(backend, r, duration_s) for r in rates]
        finally:
            backend.close()
            if priority:
                os.sched_setscheduler(0, os.SCHED_OTHER, os.sched_param(0))
    finally:
        proc.stop()


def trial_over_modbus(out_dir: str, rate_hz: float, T: float = 2.0, seed: int = 4, priority: int = 50,
                      timeout_s: float = 0.05, env: dict | None = None) -> dict:
    """One realtime trial through pam_modbus_sim + plant_node (modbus_tcp) + pam_experiment --plant
    external, and pam_offline's on the same reset draw (the device spends draw 0 at start-up) and dt:
    {"J", "J_offline", "max_e1", "max_e1_offline", "status", "loop", "x1_0", "x1_0_offline"}."""
    from pam_core.ilc.controllers import TrialSpec
    from pam_offline.config import load_config
    from pam_offline.runner import build, run_trial

    os.makedirs(out_dir, exist_ok=True)
    cfg = load_config(None, controller="barrier", trials=1, seed=seed)
    cfg.spec = TrialSpec(T=T, dt=1.0 / rate_hz, t_delta=cfg.spec.t_delta, b_eps=cfg.spec.b_eps)
    env = dict(os.environ) if env is None else env
    procs = []
    try:
        sim, port = start_sim(os.path.join(out_dir, "modbus_sim.log"), "--seed", str(cfg.seed), "--x1-0-spread",
                              str(cfg.x1_0_spread), "--rate-hz", str(rate_hz), "--realtime-priority", str(priority),
                              env=env)
        procs.append(sim)
        params = {"backend": "modbus_tcp", "backend.port": port, "backend.timeout_s": timeout_s,
                  "rate_hz": float(rate_hz), "u_o": cfg.plant.u_o, "start_pose_rad": cfg.start_pose_rad,
                  "realtime_priority": priority}
        procs.append(NodeProcess("pam_plant", "plant_node", ros_args(params=params), env=env,
                                 log_path=os.path.join(out_dir, "plant_node.log")))
        run = subprocess.run([executable("pam_bringup", "pam_experiment"), "--plant", "external", "--trials", "1",
                              "--T", str(T), "--rate-hz", str(rate_hz), "--seed", str(cfg.seed), "--rt-priority",
                              str(priority), "--no-record", "--quiet", "--out", os.path.join(out_dir, "exp")],
                             capture_output=True, text=True, timeout=300, env=env)
        alive = procs[1].alive()
    finally:
        stop_all(procs[::-1])           # plant_node first: it preloads and closes a live device
    if run.returncode != 0 or not alive:
        raise RuntimeError(f"trial over Modbus failed ({run.returncode}): {run.stdout[-1500:]} {run.stderr[-1500:]} "
                           f"{procs[1].log_text()[-1500:]}")
    trial = json.load(open(os.path.join(out_dir, "exp", "summary.json")))["trials"][0]
    plant, ctrl, valves = build(cfg)
    plant.reset()
    off = run_trial(cfg, plant, ctrl, valves, 0).summary_entry()
    return {"status": trial["status"], "J": trial["J"], "J_offline": off["J"], "max_e1": trial["max_e1"],
            "max_e1_offline": off["max_e1"], "x1_0": trial["x1_0"], "x1_0_offline": off["x1_0"],
            "loop": trial.get("loop"), "filled_samples": trial.get("filled_samples"), "samples": cfg.spec.samples}


def _floor(rate_hz: float, duration_s: float, priority: int) -> dict:
    from pam_bringup.floor import run_floor
    try:
        return run_floor(rate_hz=rate_hz, duration_s=duration_s, priority=priority)
    except RuntimeError as exc:
        return {"error": str(exc)}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog="pam_modbus_bench", description=__doc__.split("\n\n")[0])
    ap.add_argument("--rates", default="250,500,750,1000,2000", help="loop rates to measure (Hz), comma-separated")
    ap.add_argument("--duration-s", type=float, default=10.0, help="Modbus loop time per rate (s)")
    ap.add_argument("--floor-s", type=float, default=10.0, help="floor loop time per rate (s)")
    ap.add_argument("--rt-priority", type=int, default=50, help="SCHED_FIFO priority of every loop (0: none)")
    ap.add_argument("--timeout-s", type=float, default=0.005, help="the backend's timeout_s")
    ap.add_argument("--on-time", type=float, default=0.99, help="share of periods on time a sustained rate needs")
    ap.add_argument("--trial-T", type=float, default=2.0, help="length of the realtime trial (s)")
    ap.add_argument("--no-floor", action="store_true")
    ap.add_argument("--no-trial", action="store_true")
    args = ap.parse_args(argv)
    rates = [float(r) for r in args.rates.split(",")]
    log_dir = tempfile.mkdtemp(prefix="pam_modbus_bench_")
    a, b, c = os.getloadavg()
    print(f"pam_modbus_bench: {time.strftime('%Y-%m-%d %H:%M UTC', time.gmtime())}, load average {a:.2f} {b:.2f} "
          f"{c:.2f} on {os.cpu_count()} cores, priority {args.rt_priority}, logs {log_dir}", flush=True)
    loops = loop_over_modbus(rates, args.duration_s, args.timeout_s, args.rt_priority, log_dir)
    print(f"{'rate Hz':>8} | {'modbus on time':>14} {'rt p50 ms':>9} {'rt p99 ms':>9} {'rt max ms':>9} {'errors':>6} |"
          f" {'floor on time':>13} {'lat p50 ms':>10} {'lat p99 ms':>10}")
    for fig in loops:
        fl = {} if args.no_floor else _floor(fig["rate_hz"], args.floor_s, args.rt_priority)
        print(f"{fig['rate_hz']:8.0f} | {fig['on_time'] * 100:13.2f}% {fig['rt_p50_ms']:9.3f} {fig['rt_p99_ms']:9.3f} "
              f"{fig['rt_max_ms']:9.3f} {fig['device_errors']:6d} | "
              + (f"{fl['on_time'] * 100:12.2f}% {fl['latency_p50_ms']:10.3f} {fl['latency_p99_ms']:10.3f}"
                 if "on_time" in fl else fl.get("error", "-")), flush=True)
    sustained = sorted((f["rate_hz"] for f in loops if f["on_time"] >= args.on_time), reverse=True)
    if not sustained:
        print(f"no rate sustained by the Modbus path alone (on time >= {args.on_time:.0%})")
        return 1
    print(f"the Modbus path alone sustains {sustained[0]:g} Hz (on time >= {args.on_time:.0%})", flush=True)
    if args.no_trial:
        return 0
    from pam_ros.isolation import claim_domain, isolated_env
    for rate in sustained:              # through plant_node the period also holds the node's own work
        claim = claim_domain()
        try:
            t = trial_over_modbus(os.path.join(log_dir, f"trial_{rate:g}"), rate, args.trial_T,
                                  priority=args.rt_priority or 50, env=isolated_env(claim.domain_id, dict(os.environ)))
        finally:
            claim.release()
        loop = t["loop"] or {}
        print(f"realtime trial at {rate:g} Hz, T {args.trial_T} s: status {t['status']}, J {t['J']:.6g} against "
              f"pam_offline {t['J_offline']:.6g} ({(t['J'] / t['J_offline'] - 1) * 100:+.3f} %), max_e1 "
              f"{t['max_e1']:.4g} ({t['max_e1_offline']:.4g}), filled samples {t['filled_samples']} of {t['samples']}; "
              f"plant loop: on time {loop.get('on_time', float('nan')) * 100:.2f} %, latency p50 "
              f"{loop.get('latency_p50_ms', float('nan')):.3f} ms, "
              f"p99 {loop.get('latency_p99_ms', float('nan')):.3f} ms",
              flush=True)
        if loop.get("on_time", 0.0) >= args.on_time:
            print(f"sustained through plant_node: {rate:g} Hz", flush=True)
            return 0
    print(f"no rate sustained through plant_node (on time >= {args.on_time:.0%})")
    return 1


if __name__ == "__main__":
    sys.exit(main())

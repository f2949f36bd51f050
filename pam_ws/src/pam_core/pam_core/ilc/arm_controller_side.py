"""The controller side of an arm, ROS-free: pam_core.ilc.controller_side.ControllerSide's duties,
written once, over one trial of every joint (pam_core.arm.ArmTrialRunner: a TrialRunner per joint
and the one end pam_core.arm.Arm applies).

The rules are ControllerSide's, for the arm as one: arming on the running status and the reference
of the same k and trial id, stamp -> sample index, refusals, the stale-sensor watchdog, late join
(every joint at its held start pose), supersession and the end a status brings, one summary per
trial.  What is per joint:

* **the joints**: a :class:`~pam_core.ilc.controller_side.ControllerConfig` per joint (its law and
  gains, u_o, delta_u, valve range, state limits); the trial (T, rate, t_delta, b_eps) and the
  node's settings are the arm's, the same in every config.
* **the reference** (:class:`pam_core.reference.arm_references.ArmSamples` with ``facts``, the
  plant's per joint from the arm's pam/reference): each joint's own; the plant's u_o and valve
  range of each joint are checked against that joint's config (a mismatch ends the trial aborted,
  naming the joint); x1(0) per joint begins each joint's trial.
* **the state**: ``state(stamp, x1, x2, send)`` takes a value per joint; ``send(stamp, u_l, u_r)``
  gets the voltages per joint (lists); once the trial is over, every valve at its joint's u_o.
* **one end**: a guard fault, a state beyond a joint's limits or a stale sensor ends the trial of
  every joint (pam_core.arm's rule: the others stopped ``aborted`` naming the joint that ended it).
* **the store**: a WeightStore per joint, ``weights_dir/<joint>/``, owned together; on start every
  joint resumes from its newest trial, and these must be the same trial (else the start is
  refused, naming each joint's); a trial is stored for every joint or for none (a joint's failed
  save removes the files of that trial the joints before it wrote, and the trial is
  ``not_stored``; the learning goes back to the trial every joint stored).
* **the summary**: the arm's entry (pam_core.arm.ArmTrialRecord.entry: the aggregate, the one
  status and reason, ``joints`` a lone joint's entry per joint), with the loop figures and
  ``weights`` (a path per joint) where stored; the trace ``columns`` per joint.
* **the signals**: ``field_names`` are "i", "k" and ``<joint>.<field>`` of a lone joint's fields
  (x1, x2, x1d, x2d, the law's signals, valve_left, valve_right), per computed sample; the arm has
  no one barrier margin (``margin_min`` is None; each joint's is its ``<joint>.margin`` column).
"""
from __future__ import annotations

import os

from pam_core.actuation import ValveStage
from pam_core.arm import ArmTrialRunner, check_joints, joint_label
from pam_core.ilc.controller_side import ControllerSide
from pam_core.ilc.controllers import make_controller
from pam_core.ilc.safety import late_join_refusal, trial_facts_mismatch
from pam_core.ilc.trial_runner import TrialRunner
from pam_core.ilc.weights_store import WeightsError, WeightsInUse, WeightStore, expected_shapes, file_name

LONE_FIELDS = ("x1", "x2", "x1d", "x2d")


class ArmControllerSide(ControllerSide):
    """See the module docstring: ``names`` the joints, ``configs`` a ControllerConfig per joint."""

    def __init__(self, names, configs, settings, **kwargs):
        self.names, self.configs = tuple(names), list(configs)
        check_joints(self.names)
        if len(self.configs) != len(self.names):
            raise ValueError(f"{len(self.names)} joints and {len(self.configs)} controller configs")
        shared = {(c.spec, c.weights_dir, c.fresh_start, c.archive_weights, c.state_every, c.signals_block,
                   c.frozen_sensor_s) for c in self.configs}
        if len(shared) != 1:
            raise ValueError("an arm's joints run one trial: T, rate, t_delta, b_eps, the weights policy and "
                             "the signals' settings must be the same for every joint")
        super().__init__(self.configs[0], settings, **kwargs)
        self.name = ",".join(dict.fromkeys(c.controller for c in self.configs))

    # -- the joints ----------------------------------------------------------------------------------
    def _build_runner(self) -> tuple:
        ctrls = [make_controller(c.controller, c.gains, self.spec) for c in self.configs]
        valves = [ValveStage(c.u_o, c.delta_u, c.valve_limits, self.dt) for c in self.configs]
        frozen = round(self.config.frozen_sensor_s / self.dt)
        limits = [c.state_limits for c in self.configs]
        if self.engine is not None:         # e.g. the compiled step: every joint in one call per period
            return ctrls, valves, self.engine.arm_runner(self.names, ctrls, valves, self.spec, limits, frozen)
        return ctrls, valves, ArmTrialRunner(self.names, [TrialRunner(c, v, self.spec, lim, frozen_limit=frozen)
                                                          for c, v, lim in zip(ctrls, valves, limits)])

    def _has_margin(self) -> bool:
        return False

    def _field_names(self) -> tuple:
        return ("i", "k") + tuple(f"{name}.{f}" for name, ctrl in zip(self.names, self.ctrl)
                                  for f in LONE_FIELDS + tuple(ctrl.SIGNALS) + ("valve_left", "valve_right"))

    def _facts_mismatch(self, status: dict, ref) -> str | None:
        facts = getattr(ref, "facts", None)
        if facts is None:
            return f"trial k={status.get('k')}: an arm's reference without the plant's facts per joint"
        for j, c in enumerate(self.configs):
            mine = {**status, **{f: facts[f][j] for f in ("u_o", "valve_v_min", "valve_v_max")}}
            why = trial_facts_mismatch(mine, self.dt, self.spec.T, self.spec.samples, len(ref), c.u_o,
                                       c.valve_limits.v_min, c.valve_limits.v_max)
            if why is not None:
                return f"{joint_label(j, self.names[j])}: {why}"
        return None

    def _x1_0_of(self, status: dict, ref):
        return list(ref.facts["x1_0"])

    def _late_join_refusal(self, x1, x2, announced) -> str | None:
        for j, (a, b) in enumerate(zip(x1, x2)):
            why = late_join_refusal(a, b, None if announced is None else announced[j])
            if why is not None:
                return f"{joint_label(j, self.names[j])}: {why}"
        return None

    def _state_row(self, i: int, k: int, x1, x2, u_l, u_r) -> list:
        row = [i, k]
        for j, (ctrl, ref) in enumerate(zip(self.ctrl, self.runner.references)):
            sig = self.runner.runners[j].last_signals()
            row += [x1[j], x2[j], ref.x1d[i], ref.x2d[i]] + [sig[n] for n in ctrl.SIGNALS] + [u_l[j], u_r[j]]
        return row

    @staticmethod
    def _record_figures(rec) -> tuple:
        entry = rec.entry()
        entry["filled_samples"] = max(r.entry["filled_samples"] for r in rec.joints)   # the most of any joint's
        return entry, entry["J"]

    # -- the stores, one per joint ---------------------------------------------------------------------
    def _open_store(self):
        """Every joint's store, owned together, resumed from the same trial (or a fresh start for all)."""
        c = self.config
        if not c.weights_dir:
            return None
        stores, found = [], []
        try:
            for name, ctrl in zip(self.names, self.ctrl):
                stores.append(WeightStore(os.path.join(c.weights_dir, name)).acquire())
                if c.fresh_start:
                    moved = stores[-1].start_fresh(archive=c.archive_weights)
                    if moved:
                        self.log("warning", f"fresh start: joint {name}'s earlier weights moved to {moved}")
                    continue
                found.append(stores[-1].load_latest(controller=self._law(name), params=ctrl.learning_params(),
                                                    shapes=expected_shapes(ctrl)))
            self._resume(found)
        except WeightsError as exc:
            for store in stores:
                store.close()
            fresh = c.fresh_start and not isinstance(exc, WeightsInUse)
            hint = " (fresh_start with archive_weights:=true moves them aside)" if fresh else ""
            raise ValueError(f"weights_dir={c.weights_dir!r}: {exc}{hint}") from exc
        return stores

    def _law(self, name: str) -> str:
        return self.configs[self.names.index(name)].controller

    def _resume(self, found: list) -> None:
        """Every joint's learning from its newest stored trial, when every joint has stored the same one."""
        if not found or all(rec is None for rec in found):
            return
        ks = [None if rec is None else rec.k for rec in found]
        if len(set(ks)) != 1:
            held = ", ".join(f"{joint_label(j, n)}: {'none' if k is None else f'trial {k}'}"
                             for j, (n, k) in enumerate(zip(self.names, ks)))
            raise WeightsError(f"the joints' newest stored trials differ ({held}); an arm resumes from a trial "
                               f"every joint stored")
        for ctrl, rec in zip(self.ctrl, found):
            ctrl.load_memory(rec.memory, rec.k)
        self.next_k = found[0].k + 1
        self.resumed_from = os.path.join(self.config.weights_dir, "<joint>", file_name(found[0].k))
        self.stored = (found[0].k, [rec.memory for rec in found])

    def _store(self, k: int, status: str, J: float) -> tuple:
        """Trial k's learning stored for every joint, or for none: (paths, None), (None, None) when
        no joint's law learns, (None, why) when one could not be stored (the others' files of k removed)."""
        memories = [ctrl.memory() for ctrl in self.ctrl]
        if not any(memories):
            return None, None
        paths = []
        for j, (name, ctrl, store, memory) in enumerate(zip(self.names, self.ctrl, self.store, memories)):
            try:
                paths.append(store.save(k=k, controller=self._law(name), params=ctrl.learning_params(),
                                        memory=memory, meta={"status": status, "J": J}))
            except (WeightsError, OSError) as exc:
                return None, f"{joint_label(j, name)}: {exc}" + self._unstore(paths)
        self.stored = (k, memories)
        return paths, None

    @staticmethod
    def _unstore(paths) -> str:
        """Remove the files of a trial not stored for every joint; the text of any left behind."""
        left = []
        for path in paths:
            try:
                os.remove(path)
            except OSError as exc:
                left.append(f"{path} ({exc.strerror or exc})")
        return f"; could not remove {', '.join(left)}" if left else ""

    def _back_to_stored(self) -> int:
        ctrls = [make_controller(c.controller, c.gains, self.spec) for c in self.configs]
        for runner, ctrl in zip(self.runner.runners, ctrls):
            runner.ctrl = ctrl
        self.ctrl = ctrls
        if self.stored is None:
            return 0
        k, memories = self.stored
        for ctrl, memory in zip(ctrls, memories):
            if memory:
                ctrl.load_memory(memory, k)
        return k + 1

    def close(self) -> None:
        for store in self.store or ():
            store.close()

    @property
    def preload(self) -> list:
        """Every joint's u_o: the valves' rest command."""
        return [v.u_o for v in self.valves]

"""One episode's control loop: a fixed-rate step that reads the newest inputs, runs teleop and the
safety filter, drives the mode machine, sends at most one command, and logs everything.

``EpisodeLoop.step(now_ns)`` is one cycle and does no waiting, so tests drive it directly with any
pedal sequence; ``run_fixed_rate`` is the real-time scheduler around it (it measures the period
error of every cycle and counts the cycles it had to skip).
"""

from __future__ import annotations

from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field

import numpy as np
from scipy.spatial.transform import Rotation

from collect.devices.pedal import DISCARD, PREVIEW, STOP, Mark, OutcomeDecoder
from collect.episode import log as L
from collect.episode import scene3d
from collect.interrupt import Terminated
from collect.preview.align import JointInterpolationPlanner, PlanningError
from collect.preview.modes import SEGMENT_KIND, Mode, ModeMachine, Transition
from collect.teleop.safety import end_effector_chain, guarded_chain, workspace_checker

ALIGN_TOL_RAD = 0.01
ALIGN_SETTLE_S = 1.0  # the longest an align waits after its path for the measured arm to settle
MONITOR_EVERY = 5  # cycles between checks of the sim task's predicate (20 Hz at 100 Hz)
TF_EVERY = 10  # cycles between the 3D frames logged for Foxglove (10 Hz at 100 Hz)


@dataclass
class EpisodeResult:
    outcome: str  # success | failure | discarded | stopped
    reason: str
    start_ns: int
    end_ns: int
    mark_ns: int
    segments: list[dict] = field(default_factory=list)

    @property
    def wall_s(self) -> float:
        return (self.mark_ns - self.start_ns) / 1e9

    @property
    def included_s(self) -> float:
        return sum(s["end_ns"] - s["start_ns"] for s in self.segments if not s["excluded"]) / 1e9


class LoopTimer:
    """Period error (lateness against the fixed schedule) and skipped cycles."""

    def __init__(self, period_ns: int):
        self.period_ns = period_ns
        self.errors_ns: list[int] = []
        self.missed = 0
        self.first_ns: int | None = None
        self.last_ns: int | None = None

    def record(self, scheduled_ns: int, actual_ns: int) -> None:
        self.errors_ns.append(actual_ns - scheduled_ns)
        if self.first_ns is None:
            self.first_ns = actual_ns
        self.last_ns = actual_ns

    def summary(self, since: int = 0) -> dict:
        errs = np.asarray(self.errors_ns[since:], float) / 1e6
        n = len(self.errors_ns)
        span = (self.last_ns - self.first_ns) / 1e9 if n > 1 else 0.0
        return {
            "cycles": n,
            "missed_cycles": self.missed,
            "rate_hz": (n - 1) / span if span > 0 else 0.0,
            "period_err_p50_ms": float(np.percentile(errs, 50)) if len(errs) else 0.0,
            "period_err_p99_ms": float(np.percentile(errs, 99)) if len(errs) else 0.0,
            "period_err_max_ms": float(errs.max()) if len(errs) else 0.0,
        }


class _InlineExecutor:
    """A ThreadPoolExecutor's submit / shutdown that runs the call at once (a done future)."""

    def submit(self, fn, *args):
        from concurrent.futures import Future

        f = Future()
        try:
            f.set_result(fn(*args))
        except Exception as exc:
            f.set_exception(exc)
        return f

    def shutdown(self, wait: bool = True, cancel_futures: bool = False) -> None:
        pass


class EpisodeLoop:
    def __init__(
        self,
        rig,
        pipeline,
        task,
        condition: str,
        log: L.EpisodeLog,
        status: dict | None = None,
        synchronous_planning: bool = False,
        end_on_success: bool = False,
    ):
        """``synchronous_planning``: plan an align inside the cycle instead of beside the loop. Only
        for runs on a stepped clock (headless benchmarks), where a plan's wall time must not decide
        which cycle the align starts in; a real-time loop never waits on a plan. ``end_on_success``:
        the episode ends as a success when the sim task's predicate holds (a policy's evaluation)."""
        self.rig, self.pipeline, self.task, self.log = rig, pipeline, task, log
        cfg = rig.cfg
        self.dt = 1.0 / cfg.control_rate_hz
        self.end_on_success = end_on_success
        # A policy's episode keeps the preview: the operator who takes over goes through it.
        self.modes = ModeMachine(preview_enabled=(condition in ("preview", "policy")))
        self.decoder = OutcomeDecoder(cfg.pedal.layout, cfg.pedal.tap_max_s, cfg.pedal.gesture_window_s)
        kin = rig.kin
        arm_lim = dict(
            lower=kin.lower,
            upper=kin.upper,
            velocity_limit=cfg.arm.velocity_limit_rad_s,
            acceleration_limit=cfg.arm.acceleration_limit_rad_s2,
            dt=self.dt,
        )
        ad = rig.adapter
        outside = workspace_checker(kin.fk, cfg.arm.workspace_min_m, cfg.arm.workspace_max_m)
        collides = rig.hand_model.in_collision if rig.hand_model is not None else None
        self.arm_safety = guarded_chain(outside, "workspace", **arm_lim)
        self.ee_safety = end_effector_chain(collides, ad.lower, ad.upper, rig.ee_velocity_limit, self.dt)
        # The virtual robot obeys the same limits and checks, so the preview shows what the robot can do.
        self.preview_arm_safety = guarded_chain(outside, "workspace", **arm_lim)
        self.preview_ee_safety = end_effector_chain(collides, ad.lower, ad.upper, rig.ee_velocity_limit, self.dt)
        self.planner = rig.planner or JointInterpolationPlanner(
            cfg.arm.velocity_limit_rad_s, cfg.arm.acceleration_limit_rad_s2, rig.ee_velocity_limit, kin.lower, kin.upper
        )
        # Planning runs beside the loop: the loop never waits on it (the robot holds meanwhile).
        self._plan_pool = (
            _InlineExecutor() if synchronous_planning else ThreadPoolExecutor(1, thread_name_prefix="align-plan")
        )
        self.plan_future = None
        self.body_stall_ns = int(cfg.body.stall_timeout_ms * 1e6)
        self.glove_stall_ns = int(cfg.hand_input.stall_timeout_ms * 1e6)
        self.time_limit_ns = int(task.time_limit_s * 1e9)
        self.status = status if status is not None else {}
        self.segments: list[dict] = []
        self.commands_by_mode = {m: 0 for m in Mode}
        self.stalled = False
        self.stall_events = 0
        # Per input source: stalls seen by the loop, frames it used, the source's counters at start.
        self.source_stalled = {"body": False, "hand": False}
        self.input_stalls = {"body": 0, "hand": 0}
        self.frames_used = {"body": 0, "hand": 0}
        self._input_base: dict[str, dict] = {}
        self._reported_error = {"body": "", "hand": ""}
        self.result: EpisodeResult | None = None
        self.abort_reason = ""  # set from another thread (the disk watch): the next cycle ends the episode
        self._last_body_seq = self._last_glove_seq = None

    # -- lifecycle ------------------------------------------------------------------------------
    def begin(self, now_ns: int) -> None:
        rig = self.rig
        self.start_ns = now_ns
        rig.start_script(now_ns)
        self.cmd_arm = rig.arm.read_q()
        self.cmd_ee = rig.ee.read_q()
        self.arm_safety.reset(self.cmd_arm)
        self.ee_safety.reset(self.cmd_ee)
        self.preview_arm, self.preview_ee = self.cmd_arm.copy(), self.cmd_ee.copy()
        self.need_anchor = True
        self._target = None  # the virtual wrist's tool target (base frame), drawn over the views
        self.pipeline.reset()  # the pipeline lives across episodes; its anchors and hand memory do not
        self.traj = None
        self.seg_start = now_ns
        self._input_base = {"body": rig.body.stats.snapshot(), "hand": rig.hand.stats.snapshot()}
        self._cycle = 0
        if rig.monitor is not None:
            rig.monitor.reset()
        if rig.geometry is not None:  # the 3D scene for Foxglove: shapes once, their frames at 10 Hz
            if rig.scene_message is None:
                task = rig.task if rig.physics is not None else None
                scene = (task.scene, task.balls) if task else ((), 0)
                rig.scene_message = scene3d.scene_update(0, rig.geometry, *scene)
            self.log.write_proto(L.T_SCENE, now_ns, scene3d.stamped(rig.scene_message, self.log.log_time(now_ns)))
        self.log.write(L.T_EVENT, now_ns, {"t_ns": now_ns, "event": "start"})
        self._log_mode(Transition(now_ns, Mode.TELEOP, Mode.TELEOP, "episode start"))

    def _log_mode(self, tr: Transition):
        self.log.write(
            L.T_MODE,
            tr.t_ns,
            {
                "t_ns": tr.t_ns,
                "log_time_ns": self.log.log_time(tr.t_ns),
                "mode": tr.dst.value,
                "previous": tr.src.value,
                "reason": tr.reason,
            },
        )
        self.log.write(
            L.T_EVENT, tr.t_ns, {"t_ns": tr.t_ns, "event": "mode", "mode": tr.dst.value, "reason": tr.reason}
        )

    def _close_segment(self, end_ns: int, mode: Mode):
        if end_ns <= self.seg_start and self.segments:
            return
        kind = SEGMENT_KIND[mode]
        seg = {
            "index": len(self.segments),
            "kind": kind,
            "start_ns": self.seg_start,
            "end_ns": end_ns,
            "excluded": kind == "preview",
        }
        self.segments.append(seg)
        self.log.write(L.T_SEGMENT, end_ns, seg)
        self.seg_start = end_ns

    def _transition(self, tr: Transition | None):
        if tr is None:
            return
        self._close_segment(tr.t_ns, tr.src)
        self._log_mode(tr)
        if tr.dst is Mode.PREVIEW:
            # The virtual robot starts where the real one was last told to be.
            self.preview_arm, self.preview_ee = self.cmd_arm.copy(), self.cmd_ee.copy()
            self.preview_arm_safety.reset(self.preview_arm)
            self.preview_ee_safety.reset(self.preview_ee)
            self.traj = None
            self.plan_future = None  # a plan still running for an abandoned align is ignored
        elif tr.dst is Mode.ALIGN:
            self.traj = None
            self.plan_future = self._plan_pool.submit(
                self.planner.plan,
                self.cmd_arm.copy(),
                self.preview_arm.copy(),
                self.cmd_ee.copy(),
                self.preview_ee.copy(),
            )
            self.status["message"] = "planning the align"
        elif tr.dst is Mode.TELEOP:
            self.need_anchor = True
            self.traj = None

    def _start_align(self, now_ns: int) -> None:
        fut, self.plan_future = self.plan_future, None
        try:
            traj = fut.result()
        except PlanningError as exc:
            self.log.write(L.T_EVENT, now_ns, {"t_ns": now_ns, "event": "align_failed", "reason": str(exc)})
            self.status["message"] = f"align failed: {exc} (still in PREVIEW: press and release to retry)"
            self._transition(self.modes.align_failed(now_ns, str(exc)))
            return
        self.traj = traj
        self.align_start = now_ns
        self.status["message"] = ""
        # The robot has been holding still through the preview: restart the filter at rest.
        self.arm_safety.reset(self.cmd_arm)
        self.ee_safety.reset(self.cmd_ee)
        preview = self.rig.preview
        if preview is not None:  # the viewer draws the planned tool path over the views
            n = 40
            preview.set_path(
                np.array([self.rig.kin.fk(traj.sample(traj.duration_s * k / (n - 1))[0])[0] for k in range(n)])
            )
        self.log.write(
            L.T_ALIGN,
            now_ns,
            {
                "duration_s": traj.duration_s,
                "planner": traj.planner,
                "waypoints": traj.waypoints(),
                "timings_ms": traj.timings,
            },
        )

    def finish(self, now_ns: int, outcome: str, reason: str, mark_ns: int | None = None) -> EpisodeResult:
        self._close_segment(now_ns, self.modes.mode)
        self.log.write(L.T_EVENT, now_ns, {"t_ns": now_ns, "event": "outcome", "outcome": outcome, "reason": reason})
        self.log.write(L.T_EVENT, now_ns, {"t_ns": now_ns, "event": "end"})
        self._plan_pool.shutdown(wait=False, cancel_futures=True)
        self.result = EpisodeResult(
            outcome, reason, self.start_ns, now_ns, mark_ns if mark_ns is not None else now_ns, list(self.segments)
        )
        return self.result

    # -- one cycle -----------------------------------------------------------------------------
    def _abort(self, now_ns: int, event: dict, reason: str) -> EpisodeResult:
        """End the episode as aborted, the robot holding where it is; nothing more is sent."""
        self.rig.arm.hold()
        self.rig.ee.hold()
        self.log.write(L.T_EVENT, now_ns, {"t_ns": now_ns, **event})
        self.status["message"] = reason
        return self.finish(now_ns, "aborted", reason)

    def step(self, now_ns: int) -> EpisodeResult | None:
        rig, log = self.rig, self.log
        if log.error is not None:  # the episode can no longer be recorded: stop before anything is sent
            return self._abort(
                now_ns,
                {"event": "log_failed", "error": log.describe_error(), "error_ns": log.error_ns},
                f"the episode log failed: {log.describe_error()}",
            )
        if self.abort_reason:
            return self._abort(now_ns, {"event": "abort", "reason": self.abort_reason}, self.abort_reason)
        mark: Mark | None = None
        for ev in rig.pedal.poll():
            log.write(L.T_PEDAL, ev.t_ns, {"t_ns": ev.t_ns, "switch": ev.switch, "pressed": ev.pressed})
            if ev.switch == STOP and ev.pressed:
                return self.finish(now_ns, "stopped", "operator stopped the session")
            if ev.switch == DISCARD and ev.pressed:
                return self.finish(now_ns, "discarded", "operator discarded the take")
            mark = mark or self.decoder.feed(ev)
            if ev.switch == PREVIEW:
                on_pedal = getattr(self.pipeline, "on_pedal", None)  # a policy hands the robot back
                if ev.pressed and on_pedal is not None:
                    on_pedal(ev.t_ns)
                    self.log.write(L.T_EVENT, ev.t_ns, {"t_ns": ev.t_ns, "event": "intervened"})
                self._transition(self.modes.pedal(ev.pressed, ev.t_ns))
        mark = mark or self.decoder.tick(now_ns)
        for dev in (rig.arm, rig.ee):  # a driver that gave up (robot error, e-stop, bus failure)
            fault = dev.fault
            if fault:
                self.log.write(
                    L.T_EVENT,
                    now_ns,
                    {
                        "t_ns": now_ns,
                        "event": "device_fault",
                        "device": type(dev).__name__,
                        "fault": fault,
                        "code": dev.error_code,
                    },
                )
                rig.arm.hold()
                return self.finish(now_ns, "aborted", fault)
        fault = getattr(self.pipeline, "fault", "")  # a policy that outputs nonsense
        if fault:
            return self._abort(now_ns, {"event": "policy_fault", "reason": fault}, fault)
        if mark is not None:
            return self.finish(now_ns, mark.outcome, f"marked by {mark.via}", mark.t_ns)
        if now_ns - self.start_ns >= self.time_limit_ns:
            return self.finish(now_ns, "failure", f"timeout after {self.task.time_limit_s:g} s")

        body, glove = rig.body.latest(), rig.hand.latest()
        self._log_inputs(body, glove)
        each = {
            "body": body is None or now_ns - body.t_ns > self.body_stall_ns,
            "hand": glove is None or now_ns - glove.t_ns > self.glove_stall_ns,
        }
        for name, st in each.items():
            self.input_stalls[name] += st and not self.source_stalled[name]
            self.source_stalled[name] = st
        stalled = each["body"] or each["hand"]
        if stalled != self.stalled:
            self.stalled = stalled
            self.stall_events += stalled
            log.write(
                L.T_EVENT,
                now_ns,
                {
                    "t_ns": now_ns,
                    "event": "stall" if stalled else "stall_end",
                    "sources": [n for n, st in each.items() if st],
                },
            )
            if stalled:
                # Hold where the arm is, and command from there when the stream comes back.
                rig.arm.hold()
                self.cmd_arm = rig.arm.read_q()
                self.arm_safety.reset(self.cmd_arm)
        mode = self.modes.mode
        if not stalled:
            if mode is Mode.TELEOP:
                if self.need_anchor:
                    self.pipeline.anchor(body, self.cmd_arm)
                    self.need_anchor = False
                tg = self.pipeline.step(body, glove, self.cmd_arm)
                self._log_target(now_ns, tg, mode)
                self._send(now_ns, tg.arm_q, tg.ee_q, mode)
                self._target = tg.ee_pos if body.wrist is not None else None
            elif mode is Mode.PREVIEW:
                if not self.pipeline.mapper.anchored:  # pedal pressed before the first teleop cycle
                    self.pipeline.anchor(body, self.preview_arm)
                tg = self.pipeline.step(body, glove, self.preview_arm)
                self._log_target(now_ns, tg, mode)
                self._target = tg.ee_pos if body.wrist is not None else None
                qa, qe = self.preview_arm_safety(tg.arm_q), self.preview_ee_safety(tg.ee_q)
                self.preview_arm = self.preview_arm if qa is None else qa
                self.preview_ee = self.preview_ee if qe is None else qe
                pos, _ = rig.kin.fk(self.preview_arm)
                log.write(L.T_PREVIEW, now_ns, {"arm_q": self.preview_arm, "ee_q": self.preview_ee, "ee_pos": pos})
        if mode is Mode.ALIGN and self.traj is None and self.plan_future is not None and self.plan_future.done():
            self._start_align(now_ns)
            mode = self.modes.mode
        if mode is Mode.ALIGN and self.traj is not None:
            # The operator may move freely meanwhile; the robot follows the planned path only.
            t = (now_ns - self.align_start) / 1e9
            qa, qe = self.traj.sample(t)
            self._send(now_ns, qa, qe, mode)
            # Arrived when the command is at the goal and the measured arm has settled there (a servo
            # lags its command), or a settle time after the path's end at the latest.
            commanded = t >= self.traj.duration_s and np.max(np.abs(self.cmd_arm - self.traj.arm_to)) < ALIGN_TOL_RAD
            settled = np.max(np.abs(rig.arm.read_q() - self.traj.arm_to)) < ALIGN_TOL_RAD
            if commanded and (settled or t >= self.traj.duration_s + ALIGN_SETTLE_S):
                self._transition(self.modes.align_arrived(now_ns))

        arm_q, ee_q = rig.arm.read_q(), rig.ee.read_q()
        pos, _ = rig.kin.fk(arm_q)
        log.write(L.T_STATE, now_ns, {"arm_q": arm_q, "ee_q": ee_q, "ee_pos": pos})
        self._cycle += 1
        if rig.monitor is not None and self._cycle % MONITOR_EVERY == 0:
            self._watch_task(now_ns)
            if self.end_on_success and rig.monitor.value:
                return self.finish(now_ns, "success", "the task's success predicate held (sim world)")
        if rig.geometry is not None and self._cycle % TF_EVERY == 0:
            frames = scene3d.robot_frames(rig.geometry, arm_q, ee_q)
            if rig.physics is not None:
                frames.update(scene3d.object_frames(rig.physics.poses()))
            log.write_proto(L.T_TF, now_ns, scene3d.frame_transforms(log.log_time(now_ns), frames))
        self.status.update(mode=self.modes.mode.value, elapsed_s=(now_ns - self.start_ns) / 1e9, stalled=stalled)
        preview = rig.preview
        if preview is not None:  # a tuple swap: the preview thread renders it when it can
            m = self.modes.mode
            if m is Mode.PREVIEW or m is Mode.ALIGN:  # the goal the robot is (about to be) aligned to
                preview.show(m.value, self.preview_arm, self.preview_ee)
            else:
                preview.show(m.value, self.cmd_arm, self.cmd_ee)
            if self._target is not None and glove is not None:  # what the keys / pad / controller ask for
                preview.show_target(self._target, glove.closure)
        return None

    def _send(self, now_ns, arm_q, ee_q, mode: Mode):
        """Safety first; what passes is sent and logged as sent. Nothing passes: nothing is sent."""
        qa, qe = self.arm_safety(arm_q), self.ee_safety(ee_q)
        record = {"mode": mode.value}
        if qa is not None:
            self.cmd_arm = qa
            record["arm_q"] = self.rig.arm.send_q(qa)
        if qe is not None:
            self.cmd_ee = qe
            record["ee_q"] = self.rig.ee.send_q(qe)
        if qa is None and qe is None:
            return
        self.commands_by_mode[mode] += 1
        self.log.write(L.T_COMMAND, now_ns, record)

    def _log_target(self, now_ns, tg, mode: Mode):
        if not tg.ik_ok:
            self.status["message"] = f"target out of reach ({tg.ik_err_m * 1000:.0f} mm): holding"
        elif self.status.get("message", "").startswith("target out of reach"):
            self.status["message"] = ""
        self.log.write(
            L.T_TARGET,
            now_ns,
            {
                "arm_q": tg.arm_q,
                "ee_q": tg.ee_q,
                "ee_pos": tg.ee_pos,
                "ee_quat_xyzw": Rotation.from_matrix(tg.ee_rot).as_quat(),
                "ik_ok": tg.ik_ok,
                "mode": mode.value,
            },
        )

    def _watch_task(self, now_ns: int) -> None:
        """The sim task's predicate, and the objects' poses, to the log (/sim/task)."""
        mon = self.rig.monitor
        success = mon.update(now_ns)
        poses = self.rig.physics.poses()
        self.log.write(
            L.T_SIM_TASK,
            now_ns,
            {
                "t_ns": now_ns,
                "success": success,
                "holding": mon.since_ns is not None,
                "detail": mon.detail,
                "objects": {n: [*p.tolist(), *q.tolist()] for n, (p, q) in poses.items()},
            },
        )
        self.status["sim"] = ("sim success" if success else "") if mon.first_ns is None else "sim success"

    def sim_outcome(self) -> dict:
        """The sim predicate's verdict over the episode (empty without one)."""
        mon = self.rig.monitor
        if mon is None:
            return {}
        # Success is the world as the episode leaves it (a mug hung and then knocked off is a
        # failure); when it first held is kept beside it.
        rel = lambda t: (t - self.start_ns) / 1e9 if t is not None else None  # noqa: E731
        return {
            "sim_success": bool(mon.value),
            "sim_task": self.task.success.kind,
            "sim_success_t_s": rel(mon.since_ns) if mon.value else None,
            "sim_first_held_t_s": rel(mon.first_ns),
            "sim_detail": mon.detail,
        }

    def input_health(self) -> dict:
        """Each input source's counters over this episode (packets, frames, malformed by reason,
        disconnects, the newest error) with the loop's own view (stalls, frames used)."""
        out = {}
        for name, src in (("body", self.rig.body), ("hand", self.rig.hand)):
            d = src.stats.since(self._input_base.get(name, {}))
            d.update(source=src.description, stalls=self.input_stalls[name], frames_used=self.frames_used[name])
            out[name] = d
        return out

    def report_inputs(self, now_ns: int) -> dict:
        """Once a second: a new input error goes to the log, the troubles to the status line."""
        health = self.input_health()
        troubles = []
        for name, d in health.items():
            if d["last_error"] and d["last_error"] != self._reported_error[name]:
                self._reported_error[name] = d["last_error"]
                self.log.write(
                    L.T_EVENT,
                    now_ns,
                    {
                        "t_ns": now_ns,
                        "event": "input_error",
                        "source": name,
                        "error": d["last_error"],
                        "malformed": d["malformed"],
                        "disconnects": d["disconnects"],
                    },
                )
            if d["malformed"] or d["disconnects"]:
                why = ", ".join(f"{k} {n}" for k, n in d["malformed_by_reason"].items())
                troubles.append(
                    f"{name}: {d['malformed']} malformed"
                    + (f" ({why})" if why else "")
                    + (f", {d['disconnects']} disconnects" if d["disconnects"] else "")
                )
        self.status["inputs"] = "; ".join(troubles)
        return health

    def _log_inputs(self, body, glove):
        for src in {id(s): s for s in (self.rig.body, self.rig.hand)}.values():
            drain = getattr(src, "drain_raw", None)  # keys, gamepad, VR controller: their raw messages
            if drain is not None:
                for t_ns, msg in drain():
                    self.log.write(src.raw_topic, t_ns, msg)
        if body is not None and body.seq != self._last_body_seq:
            self.frames_used["body"] += 1
            self._last_body_seq = body.seq
            if body.wrist is not None:
                self.log.write(
                    L.T_WRIST,
                    body.t_ns,
                    {
                        "t_ns": body.t_ns,
                        "seq": body.seq,
                        "position": body.wrist[:3, 3],
                        "quat_xyzw": Rotation.from_matrix(body.wrist[:3, :3]).as_quat(),
                    },
                )
            else:
                self.log.write(
                    L.T_BODY,
                    body.t_ns,
                    {
                        "t_ns": body.t_ns,
                        "seq": body.seq,
                        "local_rotvec": body.local_rotvec.ravel(),
                        "root_trans": body.root_trans,
                    },
                )
        if glove is not None and glove.seq != self._last_glove_seq:
            self.frames_used["hand"] += 1
            self._last_glove_seq = glove.seq
            record = {"t_ns": glove.t_ns, "seq": glove.seq, "side": glove.side, "values_deg": glove.values_deg}
            if glove.closure is not None:
                record = {"t_ns": glove.t_ns, "seq": glove.seq, "side": glove.side, "closure": glove.closure}
            self.log.write(L.T_GLOVE, glove.t_ns, record)


def run_fixed_rate(loop: EpisodeLoop, clock, rate_hz: float, timer: LoopTimer, on_second=None) -> EpisodeResult:
    """Run ``loop.step`` on a fixed schedule until the episode ends."""
    period = int(1e9 / rate_hz)
    t_next = clock.now_ns()
    pace = getattr(clock, "release_until", None)  # a sped-up sim clock waits for the loop
    if pace is not None:
        pace(t_next + period)  # the script starts in begin(): its first cycle must not be late
    loop.begin(t_next)
    next_report = t_next + 1_000_000_000
    try:
        while True:
            if pace is not None:
                pace(t_next + period)  # the world may run one cycle ahead of the loop, no further
            try:
                clock.sleep_until(t_next)
                now = clock.now_ns()
                timer.record(t_next, now)
                result = loop.step(now)
            except KeyboardInterrupt as exc:
                # Ctrl+C (or SIGTERM/SIGHUP, collect.interrupt) ends the episode cleanly: segments
                # closed, outcome written, file finished.
                how = f"terminated ({exc})" if isinstance(exc, Terminated) else "interrupted (Ctrl+C)"
                return loop.finish(clock.now_ns(), "stopped", how)
            if result is not None:
                return result
            t_next += period
            after = clock.now_ns()
            if after > t_next + period:
                # Overran by more than a period: skip the slots that are already gone.
                skipped = (after - t_next) // period
                timer.missed += int(skipped)
                t_next += int(skipped) * period
            if on_second is not None and now >= next_report:
                on_second(now)
                next_report += 1_000_000_000
    finally:
        if pace is not None:
            pace(None)  # between episodes rig time runs freely

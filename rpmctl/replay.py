"""``rpmctl replay``: a recorded run through the real :class:`~rpmctl.loop.ControlLoop` again.

The recorded /joint_state messages become JointStates behind the HAL's replay backend and
the real loop cycles over them, in its modes and with its checks: the run's requests are
replayed from the recorded events at the cycles they were taken (``enabling the drives``
-> ``request_enable``, ``tracking ...`` -> ``submit`` of the recorded reference as a plan,
``ramped stop: why`` -> ``request_stop`` or ``request_disable``, ``fault reset`` ->
``request_reset``; a recorded fault the loop does not raise by itself from the recorded
readings is applied after its cycle).  The recomputed torques are compared with the
recorded /command.  With the profile attached to the log (the default) and the same rpmctl
version they are identical to the bit, in lockstep and in real time (/joint_state records
the SYNC's sample time the estimator differences; logs from before it replay real-time runs
only approximately); with another profile or other gains the difference is what that
controller would have done.  A job of the service begins its log with the loop already
holding (the drives were enabled before): replay brings the loop to HOLD there on cycles
before the log's first (``_resume``), so the filter state the live loop carried in is all
that differs (measured: 0 and 3e-314 N*m).
"""

from __future__ import annotations

import logging
import math
import operator
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Optional

import numpy as np
import yaml

from rpmctl_hal import cia402
from rpmctl_hal.replay import ReplayHardware
from rpmctl_hal.types import JointState, Lifecycle

from . import config as C
from .errors import LogError, SafetyFault
from .logs import LogFile
from .loop import CONTROL_CHECK_FAULTS, ControlLoop, Mode
from .trajectory import Reference

NAN = float("nan")
NEED = ("/joint_state", "/reference", "/command")
_YAML_LOADER = getattr(yaml, "CSafeLoader", yaml.SafeLoader)


def profile_from_log(lg: LogFile) -> C.RobotProfile:
    data = lg.attachments.get("profile.yaml")
    if data is None:
        raise LogError(f"{lg.path}: no profile.yaml attachment; pass --profile")
    try:
        d = yaml.load(data, Loader=_YAML_LOADER)  # libyaml's parser where built in: the same result, 10x faster
    except yaml.YAMLError as err:
        raise LogError(f"{lg.path}: the attached profile.yaml is not YAML: {err}") from None
    return C._validate(C.RobotProfile, d, f"{lg.path}:profile.yaml")


_JS_FIELDS = operator.itemgetter("t", "q1", "q2", "q3", "torque_actual1", "torque_actual2", "torque_actual3",
                                 "counts1", "counts2", "counts3", "statusword1", "statusword2", "statusword3", "fresh")
_FRESH = tuple((bool(f & 1), bool(f & 2), bool(f & 4)) for f in range(8))


def _states(rows: list[dict], path) -> list[JointState]:
    out = []
    append = out.append
    no = (NAN, NAN, NAN)
    fields = _JS_FIELDS
    try:
        for d in rows:
            t, q1, q2, q3, t1, t2, t3, c1, c2, c3, s1, s2, s3, f = fields(d)  # one C call for the 14 keys
            st = d.get("sample_time")  # the estimator's clock (logs before it was recorded: the cycle's t)
            append(JointState(
                t, (q1, q2, q3), no,
                no if t1 is None else (t1, NAN if t2 is None else t2, NAN if t3 is None else t3),
                (c1, c2, c3), (s1, s2, s3), _FRESH[f & 7], (), t if st is None else st))
    except (KeyError, TypeError) as err:
        raise LogError(f"{path}: a /joint_state message lacks a field ({err})") from None
    return out


def _gaps(states: list[JointState], loop_at: dict[float, dict], leading: bool) -> dict[int, tuple[int, bool]]:
    """State index -> (how many cycles the log lacks just before it, whether the recorder
    dropped them).  The loop's own cycle count (/loop ``cycle``) jumps by more than one there
    (a late cycle of the live loop is one cycle late, not a jump of the count).  The
    recorder's drop count (/loop ``dropped``, cumulative) rose across it: the recorder
    dropped those cycles (its queue overflowed); it did not: the loop recorded nothing there
    (a read that failed, a step that raised).  ``leading``: a log that begins at the loop's
    first cycles (a standalone run): its first recorded cycle after a drop is a gap too."""
    out = {}
    prev_c = prev_d = None
    for k, s in enumerate(states):
        row = loop_at.get(s.t)
        c = row.get("cycle") if row is not None else None
        if c is None:
            continue
        d = row.get("dropped") or 0
        if prev_c is None:
            if leading and c > 1 and d > 0:
                out[k] = (c - 1, True)
        elif c - prev_c > 1:
            out[k] = (c - prev_c - 1, d > prev_d)
        prev_c, prev_d = c, d
    return out


@dataclass
class ReplayResult:
    summary: dict
    t: np.ndarray
    tau_recorded: np.ndarray
    tau_replayed: np.ndarray
    errors: np.ndarray


_TARGET = {Lifecycle.ENABLING: cia402.State.OPERATION_ENABLED, Lifecycle.DISABLING: cia402.State.SWITCH_ON_DISABLED,
           Lifecycle.RESETTING: cia402.State.SWITCH_ON_DISABLED}


class RecordedDrives(ReplayHardware):
    """The replay backend whose transitions complete when the recorded statuswords confirm
    them, at the cycle the live HAL saw them (not at once)."""

    primed: Optional[JointState] = None  # while set, every read returns it (see _resume): no recorded state used

    def _read(self, now: float) -> JointState:
        js = self.primed
        if js is None:
            return super()._read(now)
        return js._replace(t=now, sample_time=js.sample_time + (now - js.t))

    def _transition_check(self, state: Lifecycle):
        target = _TARGET.get(state)
        # the state read last
        sw = (self.primed if self.primed is not None else self._states[self._i - 1]).statusword
        dec = cia402.state_of
        return True if target is None or (dec(sw[0]) is target and dec(sw[1]) is target and dec(sw[2]) is target) \
            else None


class _Phase:
    def __init__(self, name: str, is_path: bool):
        self.name = name
        self.is_path = is_path


class RecordedPlan:
    """The recorded reference of one TRACK stretch, as a plan the loop follows: ``sample(t)``
    gives what the live plan gave at that cycle (t = now - plan_t0, computed as the loop does)."""

    def __init__(self, name: str, t_first: float, rows: list[tuple[float, dict]], phases: list[_Phase]):
        self.name = name
        self.phases = phases
        self.windows: list = []
        self._by_t = {t - t_first: r for t, r in rows}
        self._last = rows[-1][0] - t_first
        # the plan ended where its last row is no longer TRACK (HOLD at its end); a stretch that
        # ends in TRACK was cut off (a fault, the log's end): its last row is a path cycle like
        # the others, not the plan's end (the loop would hold there and not count it)
        self.duration = self._last if rows[-1][1]["mode"] != Mode.TRACK else math.inf

    def sample(self, t: float) -> Reference:
        r = self._by_t.get(t)
        if r is None:
            raise LogError(f"replay: no recorded reference at plan time {t:.6f} s")
        return Reference(r["x"], r["y"], r["vx"], r["vy"], r["ax"], r["ay"], r["phase"])

    @property
    def end(self):
        r = self.sample(self._last)
        return r.x, r.y


class _Capture:
    """Stands in for the recorder: keeps the loop's events (the replayed commands are taken
    from ``loop.last_out`` after each cycle: the loop records no cycle here)."""

    dropped = 0

    def __init__(self):
        self.commands: dict[float, object] = {}  # t -> the ControlOutput of that cycle
        self.events: list[tuple[float, str]] = []

    def record(self, topic, t, values):
        pass

    def event(self, t, level, message, name="rpmctl"):
        self.events.append((t, message))


def _phases_from(lg: LogFile, n: int) -> list[_Phase]:
    md = lg.metadata.get("plan") or {}
    names = [x for x in md.get("phases", "").split(",") if x]
    path = {int(x) for x in md.get("path_phases", "").split(",") if x.strip().isdigit()}
    out = [_Phase(names[i] if i < len(names) else f"phase{i}",
                  (i in path) if md else (names[i].startswith("path") if i < len(names) else False))
           for i in range(max(n, len(names)))]
    return out or [_Phase("phase0", False)]


def _requests(events, index: dict[int, int], lost: Optional[list[tuple[int, int, int]]] = None
              ) -> dict[int, list[tuple[str, str]]]:
    """Cycle index -> the requests the live run made at that cycle (from its events,
    LogFile.events()).  An event of a cycle the log lacks (``lost``: (from ns, to ns, the next
    cycle's index) of each gap) is made at the first cycle after the gap."""
    out: dict[int, list] = {}
    for ns, _, msg, _ in events:
        k = index.get(ns)
        if k is None:
            k = next((nxt for a, b, nxt in lost or () if a < ns < b), None)
            if k is None:
                continue
        for prefix, kind in (("enabling the drives", "enable"), ("tracking ", "track"), ("ramped stop: ", "stop"),
                             ("fault reset", "reset"), ("FAULT ", "fault")):
            if msg.startswith(prefix):
                out.setdefault(k, []).append((kind, msg[len(prefix):]))
    return out


# cycles before a service job's log, on its first reading: a pose and a warm filter (as the
# live enable waits for), the enable, then HOLD
_RESUME_CYCLES = 40


def _resume(loop: ControlLoop, hw: "RecordedDrives", js0: JointState, ref0: dict) -> Optional[str]:
    """A log that begins with the loop holding (a job of the service: the drives were enabled
    before its log opened).  The loop is brought to HOLD on cycles before the log's first, each
    reading its first recorded state, and holds where the live loop held; then the recorded
    cycles follow.  None when it holds, else why not (the replay then starts from IDLE)."""
    p = loop.period
    hw.primed = js0
    try:
        k = 0

        def step():
            nonlocal k
            loop.step(js0.t - (_RESUME_CYCLES - k) * p, 0.0, 0)
            k += 1

        while k < 5:
            step()
        try:
            loop.request_enable(js0.t - (_RESUME_CYCLES - k) * p)
        except SafetyFault as err:
            return f"resume refused: {err}"
        while k < _RESUME_CYCLES and loop.mode is not Mode.HOLD:
            step()
        if loop.mode is not Mode.HOLD:
            return f"the drives did not enable within {_RESUME_CYCLES} cycles ({loop.mode.name})"
        loop.hold = (ref0["x"], ref0["y"])
        while k < _RESUME_CYCLES:  # the rest of the cycles: holding there, the filter settled
            step()
        return None
    finally:
        hw.primed = None


def _run(loop: ControlLoop, states, requests, refs, *, missed_cycles, phases, commands, resume=None):
    """Cycle the loop over the recorded states, making the live run's requests at their cycles;
    ``commands`` gets each cycle's ControlOutput by the cycle's time.  ``resume``: the state
    index of the first cycle after each gap in the log -> the estimator's recorded joint rates
    there after a gap of the recorder's (the estimator takes up there as the live one was,
    rather than filter across the gap), None after cycles the loop recorded nothing in (it
    filters on as live did); either way the loop finds no stall in the gap (the live loop
    cycled through it)."""
    resume = resume or {}
    n = len(states)
    diverged: list[str] = []
    recorded_faults = []
    # the recorded count is the loop's since it started (a daemon's log begins with its earlier
    # total): the first cycle's is the baseline
    prev_missed = missed_cycles.get(states[0].t, 0) if n else 0
    for k in range(n):
        now = states[k].t
        post_fault = None
        for kind, arg in requests.get(k, ()):
            try:
                if kind == "enable":
                    loop.request_enable(now)
                elif kind == "track":
                    rows = []
                    j = k
                    while j < n:  # the TRACK stretch, and the cycle that ends it (HOLD at the plan's end)
                        r = refs.get(states[j].t)
                        if r is None:
                            break
                        rows.append((states[j].t, r))
                        if r["mode"] != Mode.TRACK:
                            break
                        j += 1
                    if rows:
                        loop.submit(RecordedPlan(arg.split(":")[0], now, rows, phases))
                elif kind == "stop":
                    if arg == "disable":
                        loop.request_disable(now)
                    else:
                        loop.request_stop(arg)
                elif kind == "reset":
                    loop.request_reset(now)
                elif kind == "fault":
                    recorded_faults.append(arg)
                    post_fault = arg
            except SafetyFault as err:
                diverged.append(f"t = {now:.6f} s: {kind} refused: {err}")
        if (post_fault is not None and loop.mode is Mode.TRACK and now not in refs
                and post_fault.partition(": ")[0] in CONTROL_CHECK_FAULTS):
            # the live loop faulted in this cycle's control check (following error, saturation):
            # it recorded no reference here, so replay cannot recompute the check; it takes the
            # recorded fault at the same cycle, before the step (no command, no path cycle), as
            # live.  (A fault from the readings, a drive's statusword say, the loop finds itself.)
            reason, _, detail = post_fault.partition(": ")
            loop.external_fault(now, reason, f"replayed from the log: {detail}")
        if k in resume:  # the first cycle after a gap (the recorder's: the estimator's rates are recorded)
            loop.take_up_after_gap(resume[k])
        m = missed_cycles.get(now, prev_missed)
        loop.step(now, 0.0, max(0, m - prev_missed))
        prev_missed = m
        if loop.last_out is not None:  # what the loop would have recorded on /command
            commands[now] = loop.last_out
        if post_fault is not None and loop.mode is not Mode.FAULT:
            reason, _, detail = post_fault.partition(": ")
            loop.external_fault(now, reason, f"replayed from the log: {detail}")
    return diverged, recorded_faults


def replay(path, profile: Optional[C.RobotProfile] = None) -> ReplayResult:
    t_start = time.perf_counter()
    lg = LogFile(Path(path), need=NEED, topics=NEED + ("/loop",))
    prof = profile or profile_from_log(lg)
    js_rows = lg.decoded("/joint_state")
    states = _states(js_rows, lg.path)
    n = len(states)
    refs = {d["t"]: d for d in lg.decoded("/reference")}
    cmds = {d["t"]: d for d in lg.decoded("/command")}
    loop_rows = lg.decoded("/loop")
    missed_cum = {d["t"]: d["missed"] for d in loop_rows}
    first = refs.get(states[0].t) if states else None
    began_holding = first is not None and first["mode"] == Mode.HOLD
    gaps = _gaps(states, {d["t"]: d for d in loop_rows}, leading=not began_holding)
    # after the recorder's gaps the estimator takes up from its recorded rates; after cycles the
    # loop itself recorded nothing in (a failed read: no estimate either) it filters on as live did
    resume = {}
    for k, (_, dropped) in gaps.items():
        qd = (js_rows[k].get("qd1"), js_rows[k].get("qd2"), js_rows[k].get("qd3"))
        resume[k] = qd if dropped and None not in qd else None
    index = {round(s.t * 1e9): k for k, s in enumerate(states)}
    lost = [(round(states[k - 1].t * 1e9) if k else -1, round(states[k].t * 1e9), k) for k in gaps]
    events = lg.events()
    requests = _requests(events, index, lost)
    # what the live run recorded after the log's last cycle: its last cycles are missing
    ns_last = round(states[-1].t * 1e9) if states else None
    after_end = [(ns / 1e9, msg) for ns, _, msg, name in events
                 if ns_last is not None and ns > ns_last and name == "rpmctl"]
    n_phases = 1 + max((int(r["phase"]) for r in refs.values()), default=0)
    phases = _phases_from(lg, n_phases)
    hw = RecordedDrives(states)
    hw.configure()
    cap = _Capture()
    loop = ControlLoop(hw, prof, recorder=cap)
    loop.record_cycles = False
    loop_log = logging.getLogger("rpmctl.loop")
    level = loop_log.level
    loop_log.setLevel(logging.CRITICAL)  # the replayed faults are in the summary, not the journal
    try:
        why = _resume(loop, hw, states[0], first) if began_holding else None
        diverged, recorded_faults = _run(loop, states, requests, refs, missed_cycles=missed_cum, phases=phases,
                                         commands=cap.commands, resume=resume)
        if why is not None:
            diverged.insert(0, f"the log begins with the loop holding, and replay could not hold first: {why}")
    finally:
        loop_log.setLevel(level)
    wall = time.perf_counter() - t_start  # everything: reading, decoding, recomputing
    rows = []
    for t, c in cap.commands.items():
        rc = cmds.get(t)
        rows.append((t, (rc["tau1"], rc["tau2"], rc["tau3"]) if rc is not None else (NAN, NAN, NAN), c.tau,
                     c.ex, c.ey, refs[t]["mode"] if t in refs else -1))
    rows.sort(key=lambda r: r[0])
    T = np.array([r[0] for r in rows]) if rows else np.zeros(0)
    rec = np.array([r[1] for r in rows]).reshape(-1, 3)
    rep = np.array([r[2] for r in rows]).reshape(-1, 3)
    err = np.array([(r[3], r[4], r[5]) for r in rows]).reshape(-1, 3)
    have = ~np.isnan(rec[:, 0]) & ~np.isnan(rep[:, 0])
    diff = np.abs(rep[have] - rec[have])
    maxdiff = diff.max(axis=0) if diff.size else np.zeros(3)
    missing = sorted(set(cmds) - set(cap.commands))
    if missing:
        diverged.append(f"{len(missing)} recorded commands not recomputed (first at t = {missing[0]:.6f} s)")
    if after_end:
        t_end, msg = after_end[0]
        diverged.append(f"the log's last cycles are missing: {len(after_end)} events after its last recorded cycle "
                        f"(t = {states[-1].t:.6f} s), the first at t = {t_end:.6f} s: {msg!r} (the recorder dropped "
                        "them, or the file ends early); replay ends at the last recorded cycle")
    if diverged and gaps and not after_end:
        diverged.append(f"the log lacks {sum(c for c, _ in gaps.values())} cycles in {len(gaps)} gaps: a lifecycle "
                        "step the live loop completed inside one (an enable, a stop) is not in the log, and replay "
                        "cannot follow it there")
    tr = loop.tracking
    duration = (states[-1].t - states[0].t) if n > 1 else 0.0
    md = lg.metadata.get("profile", {})
    rms = tr.rms() if tr.n else (None, None)
    summary = {
        "log": str(lg.path),
        "profile": "attached to the log" if profile is None else str(prof.source),
        "same_profile": profile is None or md.get("sha256") in (None, prof.sha256),
        "recorded_version": lg.metadata.get("rpmctl", {}).get("rpmctl_version"),
        "cycles": n,
        "commands_compared": int(have.sum()),
        "max_abs_diff_nm": [float(v) for v in maxdiff],
        "identical": bool(have.any() and np.all(diff == 0.0) and not missing),
        "tracking_cycles": tr.n,
        "max_error_mm": [tr.max_ex * 1e3, tr.max_ey * 1e3] if tr.n else [None, None],
        "rms_error_mm": [rms[0] * 1e3, rms[1] * 1e3] if tr.n else [None, None],
        "duration_s": round(duration, 6),
        "wall_s": round(wall, 4),
        "speed_x_realtime": round(duration / wall, 1) if wall > 0 else None,
        "faults": [f"FAULT {f}" for f in recorded_faults],
        "replayed_faults": [m for _, m in cap.events if m.startswith("FAULT")],
        "final_mode": loop.mode.name,
        "diverged": diverged,
        # a job of the service: the drives were enabled before the log opened; replay brought the
        # loop to HOLD there on cycles before the log's first (_resume)
        "began_holding": began_holding,
        # cycles the log lacks (the loop's cycle count jumps), by the recorder (its drop count rose)
        # or the loop (it recorded nothing: a failed read); replay steps over them (see _run)
        "gaps": [{"t": states[k].t, "cycles_lost": c, "by": "recorder" if dropped else "loop"}
                 for k, (c, dropped) in sorted(gaps.items())],
        "cycles_lost": sum(c for c, _ in gaps.values()),
        "truncated": lg.truncated,
    }
    return ReplayResult(summary, T, rec, rep, err)


def plot_replay(res: ReplayResult, path: str, title: str = "") -> None:
    """Recorded against replayed torques (one colour per joint in every panel: solid recorded,
    dashed replayed), their difference, and the tracking errors the replay computed; the
    figures in the legends.  Time: the log's own t (seconds since the start of the run), as
    every other figure and Foxglove show it."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    t = res.t  # (it was shifted to the first recomputed command and labelled the first replayed cycle)
    colours = ("#1f77b4", "#ff7f0e", "#2ca02c")
    fig, axes = plt.subplots(3, 1, figsize=(8, 7.5), sharex=True)
    diff = res.tau_replayed - res.tau_recorded
    for i in range(3):
        axes[0].plot(t, res.tau_recorded[:, i], lw=1.2, color=colours[i], label=f"joint {i + 1} recorded")
        axes[0].plot(t, res.tau_replayed[:, i], "--", lw=1, color=colours[i], label=f"joint {i + 1} replayed")
        m = float(np.nanmax(np.abs(diff[:, i]))) if len(diff) else float("nan")
        axes[1].plot(t, diff[:, i], lw=1, color=colours[i], label=f"joint {i + 1}: max |difference| {m:.3g} N*m")
    axes[0].set_ylabel("torque (N*m)")
    axes[0].legend(fontsize=7, ncol=3, loc="upper center", bbox_to_anchor=(0.5, -0.02), frameon=False)
    axes[1].set_ylabel("replayed - recorded (N*m)")
    axes[1].legend(fontsize=7, loc="best")
    for k, name in ((0, "X"), (1, "Y")):
        e = res.errors[:, k] * 1e3
        fin = e[np.isfinite(e)]
        fig_txt = f"max {np.max(np.abs(fin)):.3f} mm, RMS {np.sqrt(np.mean(fin ** 2)):.3f} mm" if fin.size else "n/a"
        axes[2].plot(t, e, lw=1, color=("#9467bd", "#8c564b")[k], label=f"{name}, whole run: {fig_txt}")
    axes[2].set_ylabel("tracking error (mm)\nreference - measured")
    axes[2].set_title("(the summary counts the path phases only)", fontsize=8)
    axes[2].legend(fontsize=8, loc="best")
    axes[2].set_xlabel("t (s since the start of the run, as in the log)")
    for a in axes:
        a.grid(True, alpha=0.3)
    fig.suptitle(title or "replay: the recorded joint states through the live ControlLoop")
    fig.tight_layout()
    Path(path).parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=120)
    plt.close(fig)

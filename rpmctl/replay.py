"""``rpmctl replay``: recorded joint states through the live estimator and controller.

The recorded /joint_state messages become JointStates behind the HAL's replay backend;
every cycle runs the same :class:`~rpmctl.control.Estimator` and
:class:`~rpmctl.control.TaskPD` as the live loop, with the recorded reference, and the
recomputed torques are compared with the recorded /command.  With the profile attached to
the log (the default) and the same rpmctl version they are identical to the bit; with
another profile or other gains the difference is what that controller would have done.
"""

from __future__ import annotations

import time
from dataclasses import dataclass
from pathlib import Path
from typing import Optional

import numpy as np
import yaml

from rpmctl_hal.base import create
from rpmctl_hal.types import JointCommand, JointState

from . import config as C
from .control import Estimator, TaskPD
from .errors import LogError
from .logs import LogFile

NAN = float("nan")
NEED = ("/joint_state", "/reference", "/command")


def profile_from_log(lg: LogFile) -> C.RobotProfile:
    data = lg.attachments.get("profile.yaml")
    if data is None:
        raise LogError(f"{lg.path}: no profile.yaml attachment; pass --profile")
    try:
        d = yaml.safe_load(data)
    except yaml.YAMLError as err:
        raise LogError(f"{lg.path}: the attached profile.yaml is not YAML: {err}") from None
    return C._validate(C.RobotProfile, d, f"{lg.path}:profile.yaml")


def _states(lg: LogFile) -> list[JointState]:
    out = []
    append = out.append
    no = (NAN, NAN, NAN)
    try:
        for d in lg.messages("/joint_state"):
            f = d["fresh"]
            t1, t2, t3 = d["torque_actual1"], d["torque_actual2"], d["torque_actual3"]
            append(JointState(
                d["t"], (d["q1"], d["q2"], d["q3"]), no,
                no if t1 is None else (t1, NAN if t2 is None else t2, NAN if t3 is None else t3),
                (d["counts1"], d["counts2"], d["counts3"]), (d["statusword1"], d["statusword2"], d["statusword3"]),
                (bool(f & 1), bool(f & 2), bool(f & 4))))
    except (KeyError, TypeError) as err:
        raise LogError(f"{lg.path}: a /joint_state message lacks a field ({err})") from None
    return out


@dataclass
class ReplayResult:
    summary: dict
    t: np.ndarray
    tau_recorded: np.ndarray
    tau_replayed: np.ndarray
    errors: np.ndarray


def replay(path, profile: Optional[C.RobotProfile] = None) -> ReplayResult:
    t_start = time.perf_counter()
    lg = LogFile(Path(path), need=NEED, topics=NEED)
    prof = profile or profile_from_log(lg)
    states = _states(lg)
    refs = {d["t"]: d for d in lg.messages("/reference")}
    cmds = {d["t"]: d for d in lg.messages("/command")}
    hw = create("replay", states=states)
    hw.configure()
    hw.activate()
    g = prof.geometry.to_geometry()
    est = Estimator(g, prof.period_s, prof.control.velocity_filter_hz)
    pd = TaskPD(prof.control.kp_n_per_m, prof.control.kv_n_s_per_m, prof.control.torque_limit_nm)
    n = len(states)
    rows = []  # (k, now, recorded tau or None, replayed tau, ex, ey, mode)
    prev = None
    period = prof.period_s
    update, compute, write, read = est.update, pd.compute, hw.write, hw.read
    for k in range(n):
        now = states[k].t
        dt = period if prev is None else max(now - prev, 1e-6)
        prev = now
        e = update(read(now).position, dt)
        r = refs.get(now)
        if r is None:
            continue
        out = compute(e, r["x"], r["y"], r["vx"], r["vy"])
        write(JointCommand(out.tau))
        c = cmds.get(now)
        rows.append((now, (c["tau1"], c["tau2"], c["tau3"]) if c is not None else (NAN, NAN, NAN), out.tau,
                     out.ex, out.ey, r["mode"]))
    wall = time.perf_counter() - t_start  # everything: reading, decoding, recomputing
    T = np.array([r[0] for r in rows]) if rows else np.zeros(0)
    rec = np.array([r[1] for r in rows]).reshape(-1, 3)
    rep = np.array([r[2] for r in rows]).reshape(-1, 3)
    err = np.array([(r[3], r[4], r[5]) for r in rows]).reshape(-1, 3)
    have = ~np.isnan(rec[:, 0]) & ~np.isnan(rep[:, 0])
    diff = np.abs(rep[have] - rec[have])
    maxdiff = diff.max(axis=0) if diff.size else np.zeros(3)
    track = err[:, 2] == 2
    ex, ey = err[track, 0], err[track, 1]
    duration = (states[-1].t - states[0].t) if n > 1 else 0.0
    md = lg.metadata.get("profile", {})
    summary = {
        "log": str(lg.path),
        "profile": "attached to the log" if profile is None else str(prof.source),
        "same_profile": profile is None or md.get("sha256") in (None, prof.sha256),
        "recorded_version": lg.metadata.get("rpmctl", {}).get("rpmctl_version"),
        "cycles": n,
        "commands_compared": int(have.sum()),
        "max_abs_diff_nm": [float(v) for v in maxdiff],
        "identical": bool(have.any() and np.all(diff == 0.0)),
        "tracking_cycles": int(track.sum()),
        "max_error_mm": [float(np.abs(ex).max() * 1e3) if ex.size else None, float(np.abs(ey).max() * 1e3) if ey.size else None],
        "rms_error_mm": [float(np.sqrt(np.mean(ex**2)) * 1e3) if ex.size else None,
                         float(np.sqrt(np.mean(ey**2)) * 1e3) if ey.size else None],
        "duration_s": round(duration, 6),
        "wall_s": round(wall, 4),
        "speed_x_realtime": round(duration / wall, 1) if wall > 0 else None,
        "faults": [json_msg for json_msg in (m["message"] for m in lg.messages("/events")) if "FAULT" in json_msg],
        "truncated": lg.truncated,
    }
    return ReplayResult(summary, T, rec, rep, err)


def plot_replay(res: ReplayResult, path: str) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    ok = np.ones(len(res.t), dtype=bool)
    t = res.t - res.t[0] if len(res.t) else res.t
    fig, axes = plt.subplots(3, 1, figsize=(7, 6.5), sharex=True)
    for i in range(3):
        axes[0].plot(t, res.tau_recorded[ok, i], lw=1, label=f"tau{i + 1} recorded")
        axes[0].plot(t, res.tau_replayed[ok, i], "--", lw=1, label=f"tau{i + 1} replayed")
    axes[0].set_ylabel("torque (N*m)")
    axes[0].legend(fontsize=7, ncol=3)
    axes[1].plot(t, (res.tau_replayed[ok] - res.tau_recorded[ok]))
    axes[1].set_ylabel("replayed - recorded (N*m)")
    axes[2].plot(t, res.errors[ok, 0] * 1e3, label="X")
    axes[2].plot(t, res.errors[ok, 1] * 1e3, label="Y")
    axes[2].set_ylabel("tracking error (mm)")
    axes[2].legend(fontsize=8)
    axes[2].set_xlabel("time (s)")
    for a in axes:
        a.grid(True, alpha=0.3)
    fig.tight_layout()
    Path(path).parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=120)
    plt.close(fig)

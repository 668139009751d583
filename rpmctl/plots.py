"""Figures a robotics engineer would publish, drawn from the logs (never from memory).

``track_figure`` is the paper's Fig. 4: the X and Y tracking errors of one run or of
several overlaid (nominal against calibrated is the paper's comparison), over the whole
run with its phases shaded, aligned at the start of the path (t = 0 s), with markers
for faults, stops and missed cycles and the figures (max, RMS over the path phases) in
the legend.  The legend sits below the axes so that it hides no trace.

The time base is the one every command uses: **path time**, seconds since the start of
the first path phase; the approach and the first settle come before it (negative
times).  Errors are ``reference - measured``: "encoders" is the measured pose from
forward kinematics of the encoders with the run's own profile, "true" the simulator's
physics.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Optional, Sequence

import numpy as np

from .errors import LogError
from .logs import LogFile

MODE_TRACK = 2
PHASE_COLOURS = {"approach": "#d9e6f2", "settle": "#eeeeee", "path": "#e3f1df", "stop": "#fbe3c8"}


@dataclass
class Run:
    """What a figure needs from one log."""

    path: Path
    label: str
    trajectory: str
    profile: str
    t: np.ndarray  # /command times, s since the start of the run
    ex: np.ndarray  # m
    ey: np.ndarray
    phase: np.ndarray  # the plan phase of each /command sample (-1: not tracking)
    tracking: np.ndarray  # bool: the loop was in TRACK
    true_t: np.ndarray
    true_ex: np.ndarray
    true_ey: np.ndarray
    phases: list[str]
    phase_starts: list[Optional[float]]  # on the plan's clock; None: never reached (older logs)
    path_phases: set[int]
    plan_t0: Optional[float]  # run time of the first TRACK cycle
    faults: list[tuple[float, str]] = field(default_factory=list)
    stops: list[tuple[float, str]] = field(default_factory=list)
    missed: list[float] = field(default_factory=list)  # run times of cycles that came after missed ones

    @property
    def path_start(self) -> float:
        """Run time of the first path-phase cycle (the plot's t = 0)."""
        if self.plan_t0 is None:
            return float(self.t[0]) if self.t.size else 0.0
        for k in sorted(self.path_phases):
            if k < len(self.phase_starts) and self.phase_starts[k] is not None:
                return self.plan_t0 + self.phase_starts[k]
        return self.plan_t0

    def path_mask(self) -> np.ndarray:
        if not self.path_phases:
            return np.zeros(self.t.shape, bool)
        return self.tracking & np.isin(self.phase, sorted(self.path_phases))

    def stats(self) -> dict:
        """Max and RMS of the errors over the path phases, mm; None without data."""
        m = self.path_mask()
        out = {"path_cycles": int(m.sum())}
        for name, ex, ey in (("encoders", self.ex[m], self.ey[m]), ("true", *self._true_on_path())):
            if ex.size == 0:
                out[name] = None
                continue
            out[name] = {"max_mm": [float(np.max(np.abs(ex)) * 1e3), float(np.max(np.abs(ey)) * 1e3)],
                         "rms_mm": [float(np.sqrt(np.mean(ex**2)) * 1e3), float(np.sqrt(np.mean(ey**2)) * 1e3)]}
        return out

    def _true_on_path(self):
        if self.true_t.size == 0 or self.t.size == 0:
            return np.zeros(0), np.zeros(0)
        m = self.path_mask()
        keep = np.isin(self.true_t, self.t[m])
        return self.true_ex[keep], self.true_ey[keep]


def _csv_floats(text: str) -> list[float]:
    return [float(v) for v in text.split(",") if v.strip()]


def load_run(path: Path | str, label: Optional[str] = None) -> Run:
    """Read one track log (of a calibrate log, its calibration path); a log without motion is an
    error naming the file."""
    return load_runs(path, label)[0]


# a log's plans in the order they ran, by their metadata names: a calibrate log holds two
PLAN_KEYS = (("plan", None), ("plan_validation", "validation"))


def load_runs(path: Path | str, label: Optional[str] = None) -> list[Run]:
    """The runs of one log, one per plan it tracked: a track log's one; a calibrate log's
    calibration path and its validation circle, each with its own phases and path time (the
    circle was drawn as the grid's final settle, its cycles counted as the grid's path)."""
    path = Path(path)
    lg = LogFile(path, need=("/reference",),
                 topics=("/reference", "/command", "/sim/truth", "/loop", "/events"))
    ref = lg.decoded("/reference")
    cmd = lg.decoded("/command")
    if not cmd:
        raise LogError(f"{path}: no /command messages: the drives never produced torque in this run")
    rt = np.array([r["t"] for r in ref])
    rmode = np.array([r["mode"] for r in ref])
    rphase = np.array([r["phase"] for r in ref])
    rx = np.array([r["x"] for r in ref])
    ry = np.array([r["y"] for r in ref])
    t = np.array([c["t"] for c in cmd])
    idx = np.clip(np.searchsorted(rt, t), 0, max(len(rt) - 1, 0))
    same = rt[idx] == t
    tracking = same & (rmode[idx] == MODE_TRACK)
    phase = np.where(tracking, rphase[idx], -1)
    ex = np.array([c["ex"] if c["ex"] is not None else math.nan for c in cmd])
    ey = np.array([c["ey"] if c["ey"] is not None else math.nan for c in cmd])

    truth = lg.decoded("/sim/truth")
    if truth:
        tt = np.array([d["t"] for d in truth])
        j = np.clip(np.searchsorted(rt, tt), 0, len(rt) - 1)
        ok = rt[j] == tt
        true_t = tt[ok]
        true_ex = rx[j][ok] - np.array([d["x"] for d in truth])[ok]
        true_ey = ry[j][ok] - np.array([d["y"] for d in truth])[ok]
    else:
        true_t = true_ex = true_ey = np.zeros(0)

    md = lg.metadata
    faults, stops = [], []
    finished = False  # the ramped stop that disables the drives after a finished plan is no interruption
    for ns, level, msg, _ in lg.events():
        te = ns * 1e-9
        if msg.startswith("plan ") and msg.endswith(" finished"):
            finished = True
        if level >= 4:
            faults.append((te, msg))
        elif "stop" in msg and ("ramped" in msg or "requested" in msg or "signal" in msg) and not finished:
            stops.append((te, msg))
    missed = []
    prev = None  # /loop's count is the loop's since it started: a daemon's log begins with its earlier total
    for d in lg.messages("/loop"):
        if prev is not None and d["missed"] > prev:
            missed.append(d["t"])
        prev = d["missed"]
    traj = md.get("trajectory", {}).get("name") or md.get("plan", {}).get("name") or path.stem
    prof = md.get("profile", {}).get("name", "?")
    plans = [(md[k], suffix) for k, suffix in PLAN_KEYS if md.get(k, {}).get("phases")] or [(md.get("plan", {}), None)]
    # where each plan's TRACK stretch begins (a stretch: TRACK after anything else)
    track = rmode == MODE_TRACK
    begins = np.flatnonzero(track & ~np.concatenate(([False], track[:-1])))
    cuts = [float(rt[b]) for b in begins[1:len(plans)]]  # the later plans' first TRACK cycles
    plans = plans[:len(cuts) + 1]
    edges = [-math.inf] + cuts + [math.inf]
    runs = []
    for k, (plan, suffix) in enumerate(plans):
        lo, hi = edges[k], edges[k + 1]
        name = plan.get("name") if suffix else traj
        lab = label or f"{prof} ({path.name})"
        if len(plans) > 1:
            lab = f"{lab}, {'calibration path' if suffix is None else suffix} {plan.get('name', '')}".rstrip()
        sel = (t >= lo) & (t < hi)
        rsel = (rt >= lo) & (rt < hi)
        tsel = (true_t >= lo) & (true_t < hi)
        runs.append(_one_run(path, lab, name or traj, prof, plan, t[sel], ex[sel], ey[sel], phase[sel],
                             tracking[sel], true_t[tsel], true_ex[tsel], true_ey[tsel], rt[rsel], rmode[rsel],
                             rphase[rsel], [f for f in faults if lo <= f[0] < hi], [s for s in stops if lo <= s[0] < hi],
                             [m for m in missed if lo <= m < hi]))
    return runs


def _one_run(path, label, traj, prof, plan, t, ex, ey, phase, tracking, true_t, true_ex, true_ey, rt, rmode, rphase,
             faults, stops, missed) -> Run:
    if plan.get("phases"):
        phases = [p.strip() for p in plan["phases"].split(",")]
        starts = _csv_floats(plan.get("phase_starts_s", ""))
        path_phases = {int(v) for v in _csv_floats(plan.get("path_phases", ""))}
    else:  # logs written before the plan was recorded: approach (if any) and settle come first
        n = int(rphase.max()) + 1 if rphase.size else 0
        phases = [f"phase {k}" for k in range(n)]
        starts = []
        path_phases = set(range(2, max(n - 1, 3))) if n >= 4 else set(range(n))
    first_track = np.flatnonzero(rmode == MODE_TRACK)
    plan_t0 = float(rt[first_track[0]]) if first_track.size else None
    if plan_t0 is not None and not starts:  # phase starts from the reference itself
        starts = []
        for k in range(len(phases)):
            hit = np.flatnonzero((rmode == MODE_TRACK) & (rphase == k))
            starts.append(float(rt[hit[0]]) - plan_t0 if hit.size else None)  # never reached

    return Run(path, label, traj, prof, t, ex, ey, phase, tracking, true_t, true_ex, true_ey, phases, starts,
               path_phases, plan_t0, faults, stops, missed)


def _fmt(stats: Optional[dict], axis: int) -> str:
    if stats is None:
        return "n/a"
    return f"max {stats['max_mm'][axis]:.3f} mm, RMS {stats['rms_mm'][axis]:.3f} mm"


def track_figure(logs: Sequence[Path | str | Run], out: Path | str, *, labels: Sequence[str] = (),
                 title: Optional[str] = None):
    """Draw the runs' X and Y tracking errors on one figure; returns (path, figure stats).

    The figure is closed after saving; ``figure_info`` in the result lists the axes'
    labels and the legend's entries (what the tests check)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    runs = [x for i, r in enumerate(logs)
            for x in ([r] if isinstance(r, Run) else load_runs(r, labels[i] if i < len(labels) else None))]
    if not runs:
        raise ValueError("track_figure needs at least one log")
    fig, axes = plt.subplots(2, 1, figsize=(9, 6.5), sharex=True)
    colours = plt.rcParams["axes.prop_cycle"].by_key()["color"]
    base = max(runs, key=lambda r: sum(s is not None for s in r.phase_starts))  # its phases are shaded
    t_lo, t_hi = math.inf, -math.inf
    info = {"runs": []}
    for k, run in enumerate(runs):
        c = colours[k % len(colours)]
        z = run.path_start
        st = run.stats()
        info["runs"].append({"log": str(run.path), "label": run.label, **st})
        if run.t.size:
            t_lo, t_hi = min(t_lo, run.t[0] - z), max(t_hi, run.t[-1] - z)
        for marks in (run.faults, run.stops):  # the first marker stays in view when after the last sample (the
            if marks and run.t.size:           # fault's own cycle); later ones (errors while releasing) do not stretch it
                t_hi = max(t_hi, marks[0][0] - z)

        def both(stats):
            return f"X {_fmt(stats, 0)}; Y {_fmt(stats, 1)}"

        for axis, (ax, e, te) in enumerate(((axes[0], run.ex, run.true_ex), (axes[1], run.ey, run.true_ey))):
            first = axis == 0
            ax.plot(run.t - z, e * 1e3, color=c, lw=1.0,
                    label=f"{run.label}, encoders (solid): {both(st['encoders'])}" if first else None)
            if run.true_t.size:
                ax.plot(run.true_t - z, te * 1e3, color=c, lw=1.0, ls="--",
                        label=f"{run.label}, true from the simulator (dashed): {both(st['true'])}" if first else None)
            for tf, _ in run.faults:
                ax.axvline(tf - z, color="red", lw=1.2, label="fault" if first and k == 0 else None)
            for ts_, _ in run.stops:
                ax.axvline(ts_ - z, color="darkorange", lw=1.2, ls="-.", label="stop" if first and k == 0 else None)
            if run.missed:
                ax.plot(np.array(run.missed) - z, np.zeros(len(run.missed)), "|", color="purple", ms=10,
                        label="cycle after missed ones" if first and k == 0 else None)
    # the phases of the first run, shaded
    if base.plan_t0 is not None:
        z = base.path_start
        known = [(k, base.plan_t0 + s - z) for k, s in enumerate(base.phase_starts) if s is not None]
        span = (t_hi - t_lo) if math.isfinite(t_hi - t_lo) else 1.0
        ends = [b for _, b in known[1:]] + [t_hi if math.isfinite(t_hi) else known[-1][1] + 1.0] if known else []
        for (k, a), b in zip(known, ends):
            name = base.phases[k] if k < len(base.phases) else f"phase {k}"
            kind = "path" if k in base.path_phases else name.split()[0]
            colour = PHASE_COLOURS.get(kind, "#f4f4f4")
            for ax in axes:
                ax.axvspan(a, b, color=colour, alpha=0.8, lw=0, zorder=0)
            if b - a > 0.04 * span:  # (a calibration path's 200 short phases: shaded, not each named)
                axes[0].text(0.5 * (a + b), 1.0, name, transform=axes[0].get_xaxis_transform(), ha="center",
                             va="bottom", fontsize=7, color="dimgray")
    if not any(r.path_mask().any() for r in runs):
        for ax in axes:
            ax.text(0.5, 0.5, "no path cycles ran (see the fault / stop markers)", transform=ax.transAxes,
                    ha="center", va="center", color="red")
    for ax, name in ((axes[0], "X"), (axes[1], "Y")):
        ax.set_ylabel(f"{name} error (mm)")
        ax.grid(True, alpha=0.3)
        ax.axhline(0.0, color="black", lw=0.5)
    axes[1].set_xlabel("path time (s): 0 = start of the path; the approach and settle come before")
    if math.isfinite(t_lo):
        pad = 0.01 * (t_hi - t_lo)  # a marker on either end is drawn, not on the frame
        axes[1].set_xlim(t_lo - pad, t_hi + pad)
    fig.suptitle(title or f"{base.trajectory}: tracking error, reference - measured (the paper's Fig. 4)")
    handles, texts = [], []
    for ax in axes:
        h, lab = ax.get_legend_handles_labels()
        handles += h
        texts += lab
    rows = len(texts)
    fig.legend(handles, texts, loc="lower center", ncol=1, fontsize=7, frameon=False)
    fig.tight_layout(rect=(0, min(0.45, 0.035 * rows + 0.02), 1, 0.97))
    out = Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out, dpi=120)
    info["figure"] = {"path": str(out), "ylabels": [a.get_ylabel() for a in axes], "xlabel": axes[1].get_xlabel(),
                      "xlim": [float(v) for v in axes[1].get_xlim()],
                      "legend": texts, "title": fig._suptitle.get_text() if fig._suptitle else ""}
    plt.close(fig)
    return out, info


def cmd_plot(args) -> int:
    """``rpmctl plot A.mcap [B.mcap ...]``: the runs' tracking errors on one figure."""
    import json

    logs = [Path(p) for p in args.logs]
    labels = list(args.label or [])
    if len(labels) > len(logs):
        from .errors import ConfigError

        raise ConfigError(f"--label given {len(labels)} times for {len(logs)} logs", field="--label")
    out = Path(args.output) if args.output else logs[0].with_suffix(".errors.png")
    path, info = track_figure(logs, out, labels=labels, title=args.title)
    if args.json:
        print(json.dumps({"ok": True, "written": [str(path)], **info}, indent=2))
        return 0
    for r in info["runs"]:
        enc, tru = r["encoders"], r["true"]
        print(f"{r['label']}: {r['path_cycles']} path cycles")
        for name, s in (("encoders", enc), ("true", tru)):
            if s is not None:
                print(f"  {name:8s} max X {s['max_mm'][0]:.4f} mm, Y {s['max_mm'][1]:.4f} mm; "
                      f"RMS X {s['rms_mm'][0]:.4f} mm, Y {s['rms_mm'][1]:.4f} mm")
            elif name == "encoders":
                print("  encoders n/a (no path cycles)")
    print(f"wrote {path}")
    return 0

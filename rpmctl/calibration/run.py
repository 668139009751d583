"""``rpmctl calibrate`` and ``rpmctl identify``: collect, identify, validate, report."""

from __future__ import annotations

import csv
import datetime as _dt
import hashlib
import logging
import time
from pathlib import Path
from typing import Optional, Sequence

import numpy as np
import yaml

from .. import config as C
from .. import kinematics as K
from ..errors import ConfigError
from .identify import DESettings, Identification, identify
from .params import NAMES, UNITS, keyed, parse_datum, satisfy_datum, to_vector

log = logging.getLogger(__name__)

PATHS = {"grid": "calibration_grid", "paper": "calibration_circle"}
VALIDATION = "validation_circle"


def resolve_path(spec: str) -> C.Trajectory:
    name = PATHS.get(spec, spec)
    traj = C.load_trajectory(name)
    if traj.samples is None:
        raise ConfigError(f"{traj.source}: samples: a calibration path needs a samples block (count, settle_s, average_s)")
    return traj


def settings_from_args(paper: bool, seed: int, maxiter: Optional[int]) -> DESettings:
    if paper:
        return DESettings.paper(seed=seed, maxiter=maxiter or 5000)
    return DESettings(seed=seed, maxiter=maxiter or DESettings.maxiter)


# ------------------------------------------------------------------ readings from files
def read_readings(path: Path) -> dict[int, np.ndarray]:
    """{set: (M, 3) readings} from a calibration MCAP log or a readings CSV."""
    path = Path(path)
    sets: dict[int, list] = {}
    if path.suffix == ".csv":
        try:
            with open(path, newline="") as f:
                rows = list(csv.DictReader(f))
        except OSError as err:
            raise ConfigError(f"{path}: cannot read: {err.strerror}") from err
        need = {"q1_rad", "q2_rad", "q3_rad"}
        if not rows or not need <= set(rows[0]):
            raise ConfigError(f"{path}: not a readings CSV: needs columns {sorted(need)} (and optionally set)")
        for k, r in enumerate(rows, start=2):
            try:
                sets.setdefault(int(r.get("set") or 0), []).append([float(r["q1_rad"]), float(r["q2_rad"]), float(r["q3_rad"])])
            except ValueError as err:
                raise ConfigError(f"{path}: line {k}: {err}") from None
    else:
        from ..logs import open_log

        with open_log(path, need=("/calibration/sample",), topics=("/calibration/sample",)) as lg:
            for d in lg.messages("/calibration/sample"):
                sets.setdefault(int(d["set"]), []).append([d["q1"], d["q2"], d["q3"]])
    if 0 not in sets:
        raise ConfigError(f"{path}: no calibration readings (set 0)")
    return {k: np.array(v, float) for k, v in sets.items()}


# ------------------------------------------------------------------ the report
def validate(q_val: np.ndarray, geometries: dict[str, K.Geometry]) -> dict:
    out = {}
    for name, g in geometries.items():
        try:
            out[name] = K.aj_rmse(g, q_val)
        except K.KinematicsError as err:
            out[name] = None
            log.warning("AJ-RMSE of %s: %s", name, err)
    return out


def build_report(ident: Identification, profile: C.RobotProfile, q_val: Optional[np.ndarray],
                 build: Optional[C.SimBuildModel], data_sha: str, data_source: str, t_total: float) -> dict:
    nominal = profile.geometry.to_geometry()
    identified = ident.geometry
    geoms = {"nominal": nominal, "identified": identified}
    if build is not None:
        geoms["true_build"] = build.geometry.to_geometry()
    report = {
        "parameters": ident.parameters_dict("refined"),
        "parameters_de": ident.parameters_dict("de"),
        "nominal_parameters": {k: round(v, 9) for k, v in keyed(to_vector(nominal)).items()},
        "std": ident.std,
        "objective": {"de": ident.de.objective, "refined": ident.refined.objective, "unit": "m^4"},
        "de": {"generations": ident.de.iterations, "evaluations": ident.de.evaluations, "time_s": round(ident.de.time_s, 3),
               "message": ident.de.message, "settings": ident.settings.__dict__},
        "refinement": {"evaluations": ident.refined.evaluations, "time_s": round(ident.refined.time_s, 3),
                       "message": ident.refined.message},
        "condition_number": round(ident.condition_number, 3),
        "condition_number_without_datum": float(f"{ident.condition_number_without_datum:.4g}"),
        "singular_values": [float(f"{v:.5g}") for v in ident.singular_values],
        "residual_rms_m2": ident.residual_rms_m2,
        "datum": ident.datum.as_dict(),
        "samples": ident.samples,
        "at_bounds": ident.at_bounds,
        "warnings": list(ident.warnings),
        "trusted": not ident.at_bounds and ident.condition_number < C.TRUSTED_CONDITION,
        "data": {"source": data_source, "sha256": data_sha},
        "time_s": round(t_total, 3),
    }
    if q_val is not None and len(q_val):
        aj = validate(q_val, geoms)
        report["aj_rmse_rad"] = aj
        report["validation_samples"] = int(len(q_val))
        if aj.get("identified") is not None and aj.get("nominal"):
            report["aj_rmse_improvement"] = round(aj["nominal"] / max(aj["identified"], 1e-300), 3)
    if build is not None:
        true_p = satisfy_datum(to_vector(build.geometry.to_geometry()), nominal, ident.datum)
        err = ident.refined.parameters - true_p
        report["errors_vs_build"] = {k: float(f"{v:.6g}") for k, v in keyed(err).items()}
        report["true_build_parameters_datum_equivalent"] = {k: round(v, 9) for k, v in keyed(true_p).items()}
        lens = np.abs(err[:9]).max() * 1e3
        report["max_length_error_mm"] = round(float(lens), 6)
        report["max_bias_error_rad"] = float(f"{np.abs(err[9:]).max():.6g}")
    return report


CLOSURE_MARGIN = 4.0  # the calibrated closure tolerance: this many times the worst residual seen
CLOSURE_FLOOR_MM = 1.5


def calibrated_closure_tolerance_mm(geometry: K.Geometry, readings, nominal_mm: float) -> float:
    """The closure tolerance a calibrated profile can afford: the readings agree with the
    identified model to within the noise, so ``CLOSURE_MARGIN`` x their worst closure
    residual (at least ``CLOSURE_FLOOR_MM``, at most the profile's own value) still passes
    every pose the calibration saw and catches a slipped zero or gear much earlier."""
    q = np.concatenate([np.asarray(r, float).reshape(-1, 3) for r in readings if r is not None and len(r)])
    with np.errstate(invalid="ignore"):
        r = np.nanmin(K.closure_residuals(geometry, q), axis=-1) * 1e3
    worst = float(np.nanmax(r)) if np.isfinite(r).any() else nominal_mm
    return round(min(nominal_mm, max(CLOSURE_FLOOR_MM, CLOSURE_MARGIN * worst)), 2)


def calibrated_profile(profile: C.RobotProfile, ident: Identification, report: dict, readings=()) -> dict:
    """The nominal profile with the identified geometry and, from ``readings`` (encoder
    triples, rad), a closure tolerance fitted to the calibrated model."""
    d = C.profile_to_dict(profile)
    d["name"] = f"{profile.name}-calibrated"
    d["geometry"] = ident.geometry.to_mm_dict()
    if len(readings):
        tol = calibrated_closure_tolerance_mm(ident.geometry, readings, profile.limits.closure_tolerance_mm)
        d.setdefault("limits", {})["closure_tolerance_mm"] = tol
        report["closure_tolerance_mm"] = tol
    d["provenance"] = {
        "calibrated_from": str(profile.source),
        "date": _dt.datetime.now().astimezone().isoformat(timespec="seconds"),
        "data": report["data"],
        "datum": report["datum"]["description"],
        "objective_m4": report["objective"]["refined"],
        "condition_number": report["condition_number"],
        "at_bounds": report["at_bounds"],
        "aj_rmse_rad": report.get("aj_rmse_rad"),
        "samples": report["samples"],
        "trusted": report["trusted"],
        "rpmctl_version": _version(),
    }
    return d


def write_profile(path: Path, data: dict, nominal_source: Optional[str]) -> None:
    path = Path(path)
    if nominal_source and path.resolve() == Path(nominal_source).resolve():
        raise ConfigError(f"--output {path}: refusing to overwrite the nominal profile; choose another file")
    path.parent.mkdir(parents=True, exist_ok=True)
    header = ("# Calibrated by rpmctl: the nominal profile with the identified geometry.\n"
              "# Its provenance block says from what data, with which datum, and how well it validated.\n")
    path.write_text(header + yaml.safe_dump(data, sort_keys=False, default_flow_style=None))


def _version():
    from .. import __version__

    return __version__


def sha256_of(path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for chunk in iter(lambda: f.read(1 << 20), b""):
            h.update(chunk)
    return h.hexdigest()


# ------------------------------------------------------------------ plots (the paper's Fig. 3)
def plot_target(spec: Path, default_name: str, beside: str = "") -> Path:
    """``--plot`` is a file when it names one (``fig.png``), else a directory to write into.
    ``beside``: a second figure's infix next to a named file (``fig.identification.png``)."""
    spec = Path(spec)
    if spec.suffix.lower() in (".png", ".pdf", ".svg"):
        return spec.with_name(spec.stem + beside + spec.suffix) if beside else spec
    return spec / default_name


def plot_validation(q_val: np.ndarray, geoms: dict[str, K.Geometry], target: Path) -> list[str]:
    """The paper's Fig. 3: the actuated-joint errors on the validation circle, per model.

    ``q_hat`` is what the model predicts for the encoder from the other encoders: the
    end-effector from forward kinematics of the measured readings, then inverse kinematics,
    both with the model under test; its error ``q_hat - q`` is zero for a perfect model.  One
    column per model, each on its own scale (the nominal model's errors are mrad, the
    identified model's and the true build's urad), the AJ-RMSE of each in its title and
    each joint's RMS in the legend.  Returns the paths written."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    out = plot_target(target, "validation_joint_errors.png")
    out.parent.mkdir(parents=True, exist_ok=True)
    names = list(geoms)
    fig, axes = plt.subplots(3, len(names), figsize=(4.2 * len(names), 7.0), sharex=True, squeeze=False)
    j = np.arange(len(q_val))
    colours = {"nominal": "#1f77b4", "identified": "#ff7f0e", "true build": "#2ca02c"}
    for c, name in enumerate(names):
        g = geoms[name]
        qhat = K.inverse(g, K.forward(g, q_val), check=False)
        err = K.wrap_angle(qhat - q_val)
        aj = float(np.sqrt(np.nanmean(np.sum(err**2, axis=1))))
        big = np.nanmax(np.abs(err)) >= 1e-3
        scale, unit = (1e3, "mrad") if big else (1e6, "urad")
        for i in range(3):
            ax = axes[i, c]
            rms = float(np.sqrt(np.nanmean(err[:, i] ** 2)))
            ax.plot(j, err[:, i] * scale, color=colours.get(name, None), lw=1.2,
                    label=f"joint {i + 1}: RMS {rms * scale:.3g} {unit}")
            ax.axhline(0.0, color="black", lw=0.5)
            ax.grid(True, alpha=0.3)
            ax.legend(fontsize=7, loc="best")
            if c == 0:
                ax.set_ylabel(f"joint {i + 1}: q_hat - q")
            ax.set_title(f"{name}: AJ-RMSE {aj:.3g} rad ({unit})" if i == 0 else "", fontsize=9)
        axes[-1, c].set_xlabel("validation sample")
    fig.suptitle("Actuated-joint errors on the validation circle (the paper's Fig. 3)\n"
                 "q_hat = IK(FK(q)) with the model under test, q the measured encoder angles", fontsize=10)
    fig.tight_layout()
    fig.savefig(out, dpi=120)
    plt.close(fig)
    return [str(out)]


def plot_identification(report: dict, de_history: Sequence[float], target: Path) -> list[str]:
    """How the identification got its result: the DE convergence (best objective per
    generation, and where the refinement ended), and each parameter's identified offset from
    the nominal value with +-2 standard deviations, beside the true build's where it is known
    (the simulator), lengths in mm and encoder biases in mrad.  Returns the paths written."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    out = plot_target(target, "identification.png", ".identification")  # --plot fig.png: Fig. 3's; this beside it
    out.parent.mkdir(parents=True, exist_ok=True)
    fig, axes = plt.subplots(1, 3, figsize=(15, 4.6), gridspec_kw={"width_ratios": [1.1, 1.5, 0.8]})
    ax = axes[0]
    hist = np.asarray(list(de_history), float)
    d, ref = report["de"], report["objective"]
    if hist.size:
        ax.semilogy(np.arange(1, hist.size + 1), hist, color="#1f77b4", lw=1.4,
                    label=f"DE best: {ref['de']:.3g} m^4 after {d['generations']} generations")
    if ref.get("refined") and ref["refined"] > 0:
        ax.axhline(ref["refined"], color="#d62728", ls="--", lw=1.2,
                   label=f"after refinement: {ref['refined']:.3g} m^4")
    ax.set_xlabel("generation")
    ax.set_ylabel("objective (sum of squared residuals, m^4)")
    ax.set_title(f"DE convergence: {d['evaluations']} evaluations in {d['time_s']} s", fontsize=9)
    ax.grid(True, which="both", alpha=0.3)
    ax.legend(fontsize=7, loc="upper right")
    truth = report.get("true_build_parameters_datum_equivalent") or {}
    for ax, unit, scale, shown in ((axes[1], "mm", 1.0, "mm"), (axes[2], "rad", 1e3, "mrad")):
        keys = [f"{n}_{UNITS[n]}" for n in NAMES if UNITS[n] == unit]
        x = np.arange(len(keys))
        off = np.array([report["parameters"][k] - report["nominal_parameters"][k] for k in keys]) * scale
        sd = np.array([report["std"].get(k) or 0.0 for k in keys]) * scale
        ax.bar(x, off, color="#ff7f0e", alpha=0.85, label="identified - nominal")
        ax.errorbar(x, off, yerr=2 * sd, fmt="none", ecolor="black", capsize=3, lw=1,
                    label=f"+-2 std (largest {2 * sd.max():.2g} {shown})")
        if truth:
            tv = np.array([truth[k] - report["nominal_parameters"][k] for k in keys]) * scale
            ax.plot(x, tv, "x", color="#2ca02c", ms=8, mew=2, label="true build - nominal")
        ax.axhline(0.0, color="black", lw=0.5)
        ax.set_xticks(x, [k.rsplit("_", 1)[0] for k in keys], rotation=45, fontsize=8)
        ax.set_ylabel(f"offset from nominal ({shown})")
        ax.grid(True, axis="y", alpha=0.3)
        ax.legend(fontsize=7, loc="best")
    axes[1].set_title("lengths and base coordinates", fontsize=9)
    axes[2].set_title("encoder biases", fontsize=9)
    fig.suptitle(f"Identification of the 12 kinematic parameters ({report['samples']} samples, datum: "
                 f"{report['datum']['description']})", fontsize=10)
    fig.tight_layout()
    fig.savefig(out, dpi=120)
    plt.close(fig)
    return [str(out)]


def plot_line_check(logs: dict, target: Path) -> list[str]:
    """The paper's Fig. 4 from the line check: the nominal and the calibrated run overlaid."""
    from ..plots import track_figure

    out = plot_target(target, "line_check_errors.png", ".line_check")
    track_figure([logs["nominal"], logs["calibrated"]], out, labels=["nominal profile", "calibrated profile"],
                 title="The paper's line on the simulator: nominal vs calibrated profile (the paper's Fig. 4)")
    return [str(out)]


# ------------------------------------------------------------------ the commands' bodies
def run_de(q_cal, profile, datum_spec, settings, *, progress=None):
    """The identification from the calibration readings alone (the validation readings only
    judge it: build_report); the result and its time in seconds."""
    nominal = profile.geometry.to_geometry()
    datum = parse_datum(datum_spec, nominal)
    t0 = time.perf_counter()
    ident = identify(q_cal, nominal, datum, settings, progress=progress)
    return ident, time.perf_counter() - t0


def run_identify(q_cal, q_val, profile, datum_spec, settings, *, build=None, data_sha="", data_source="",
                 progress=None):
    ident, seconds = run_de(q_cal, profile, datum_spec, settings, progress=progress)
    report = build_report(ident, profile, q_val, build, data_sha, data_source, seconds)
    return ident, report


def print_report(r: dict) -> None:
    print(f"identification  {r['samples']} samples, datum: {r['datum']['description']}")
    d = r["de"]
    print(f"DE              {d['generations']} generations, {d['evaluations']} evaluations, {d['time_s']} s, "
          f"objective {r['objective']['de']:.4e} m^4")
    print(f"refinement      {r['refinement']['evaluations']} evaluations, {r['refinement']['time_s']} s, "
          f"objective {r['objective']['refined']:.4e} m^4")
    print(f"conditioning    condition number {r['condition_number']:.4g} with the datum "
          f"({r['condition_number_without_datum']:.3g} without: the invisible direction)")
    print(f"                singular values {', '.join(f'{v:.3g}' for v in r['singular_values'])}")
    err = r.get("errors_vs_build")
    head = f"{'parameter':12} {'nominal':>12} {'identified':>12} {'std':>10}"
    print(head + (f" {'error vs build':>15}" if err else ""))
    for n in NAMES:
        key = f"{n}_{UNITS[n]}"
        unit = UNITS[n]
        fmt = (lambda v: f"{v:12.4f}") if unit == "mm" else (lambda v: f"{v:12.4e}")
        sd = r["std"].get(key)
        sd_s = "-" if sd is None else f"{sd:10.2e}"  # (a 1e-5 mm std printed as 0.0000)
        line = f"{key:12} {fmt(r['nominal_parameters'][key])} {fmt(r['parameters'][key])} {sd_s:>10}"
        if err:
            line += f" {err[key]:15.4g}"
        print(line)
    if "aj_rmse_rad" in r:
        aj = r["aj_rmse_rad"]
        parts = [f"{k} {v:.4e}" for k, v in aj.items() if v is not None]
        print(f"AJ-RMSE         {', '.join(parts)} rad on {r['validation_samples']} validation samples"
              + (f" ({r['aj_rmse_improvement']}x better than nominal)" if "aj_rmse_improvement" in r else ""))
    for w in r["warnings"]:
        print(f"WARNING: {w}")
    print("result          " + ("trusted" if r["trusted"] else "NOT TRUSTED (see the warnings)"))

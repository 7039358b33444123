"""`formation-mpc demo` (and `make demo`): the paper's experiment end to end.

The four trials of Sec. IV-B (`formation_mpc.reproduce`: line and GT, "leader only" and "all ones") with their
figures and table, plus Sec. II: the heading analysis of Theorem II.3 (Fig. 2) for ω_fd = 5 and 100 and one
follower tracking a leader on an arc with the saturated ε-point controller (`section_two`).
"""

from __future__ import annotations

import json
import math
from pathlib import Path
from typing import Any

import numpy as np

from formation_mpc.analysis import analyze_heading, simulate_tracking, unstable_equilibrium
from formation_mpc.follower import limits_array

#: The paper's Fig. 2 values: v_fd [m/s], ε [m], and the two ω_fd [rad/s].
FIG2_V_FD, FIG2_EPS, FIG2_OMEGAS = 0.5, 0.1, (5.0, 100.0)

#: The tracking example: leader arc (radius v_l/ω_l = 2 m, one full turn), one follower behind-left of the
#: leader starting 1.2 m off and facing away from the direction of travel; limits [ε, k_track, v_max, ω_max].
ARC = {"v_l": 0.5, "omega_l": 0.25, "t_end": 25.0, "dt": 0.01}
TAU = (-0.5, 0.5)
START = (-1.5, -0.5, math.pi / 2.0)
LIMITS = (0.1, 1.5, 1.0, 4.0)


def run_demo(
    out_dir: str | Path, duration: float | None = None, force: bool = False, fmt: str = "png", dpi: int = 150
) -> dict[str, Any]:
    """The paper's trials (`reproduce.reproduce` into out_dir) and `section_two` into out_dir/section2;
    returns {"rows": the trials' rows, "section2": section_two's summary}. duration [s] shortens every trial."""
    from formation_mpc.reproduce import reproduce

    out = Path(out_dir)
    rows = reproduce(out, duration=duration, force=force, fmt=fmt, dpi=dpi)
    sec2 = section_two(out / "section2", fmt=fmt, dpi=dpi)
    for line in sec2["report"]:
        print(line)
    print(f"wrote {len(sec2['files'])} files into {out / 'section2'}")
    return {"rows": rows, "section2": sec2}


def section_two(out_dir: str | Path, fmt: str = "png", dpi: int = 150) -> dict[str, Any]:
    """Sec. II of the paper: Fig. 2 for both ω_fd and the tracking example; writes the figures and summary.json
    into out_dir; returns the summary (also with "files" and "report", lines to print)."""
    from formation_mpc.viz import save_figure
    from formation_mpc.viz.heading import heading_figure, tracking_figure

    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    files: list[Path] = []
    report: list[str] = []
    summary: dict[str, Any] = {"heading": [], "tracking": {}}

    for omega_fd in FIG2_OMEGAS:
        res = analyze_heading(FIG2_V_FD, FIG2_EPS, omega_fd)
        d = res.to_dict()
        summary["heading"].append({k: v for k, v in d.items() if k != "convergence_time_s"})
        files.append(save_figure(heading_figure(res), out / f"heading_omega_fd_{omega_fd:g}.{fmt}", dpi=dpi))
        t = res.convergence_time_s[np.isfinite(res.convergence_time_s)]
        lo, hi = res.vdot_nonpositive_interval
        report.append(
            f"heading v_fd={FIG2_V_FD:g} eps={FIG2_EPS:g} omega_fd={omega_fd:g}: "
            f"e* = {res.unstable_equilibrium:.6f} rad, "
            f"Vdot <= 0 on [{lo:.6f}, {hi:.6f}), max convergence time {t.max():.3f} s"
        )

    limits = limits_array(*LIMITS, n=1)
    run = simulate_tracking(
        np.array([TAU]),
        [0.0, 0.0, 0.0],
        ARC["v_l"],
        ARC["omega_l"],
        np.array([START]),
        limits,
        ARC["t_end"],
        ARC["dt"],
        method="exact",
    )
    files.append(save_figure(tracking_figure(run), out / f"tracking_arc.{fmt}", dpi=dpi))
    pos = np.linalg.norm(run.position_error[:, 0], axis=-1)
    eps_err = np.linalg.norm(run.eps_point_error[:, 0], axis=-1)
    e = run.heading_error[:, 0]
    late = run.t >= run.t[-1] - 5.0
    v_fd = float(run.v_fd[-1, 0])
    summary["tracking"] = {
        "leader": {"v_l": ARC["v_l"], "omega_l": ARC["omega_l"], "radius_m": ARC["v_l"] / ARC["omega_l"]},
        "tau": list(TAU),
        "start_pose": list(START),
        "limits": dict(zip(("eps", "k_track", "v_max", "omega_max"), LIMITS, strict=True)),
        "dt_s": ARC["dt"],
        "t_end_s": ARC["t_end"],
        "plant": "input held for dt, unicycle moved exactly along the arc (step_exact)",
        "v_fd": v_fd,
        "unstable_equilibrium": unstable_equilibrium(v_fd, LIMITS[0], ARC["omega_l"]),
        "initial_position_error_m": float(pos[0]),
        "final_position_error_m": float(pos[-1]),
        "max_position_error_last_5s_m": float(pos[late].max()),
        "final_eps_point_error_m": float(eps_err[-1]),
        "final_heading_error_rad": float(e[-1]),
        "max_abs_v": float(np.abs(run.inputs[..., 0]).max()),
        "max_abs_omega": float(np.abs(run.inputs[..., 1]).max()),
    }
    report.append(
        f"tracking on an arc of radius {ARC['v_l'] / ARC['omega_l']:g} m: position error {pos[0]:.3f} m -> "
        f"{pos[-1]:.2e} m after {ARC['t_end']:g} s (eps-point error {eps_err[-1]:.2e} m, heading error {e[-1]:.2e} rad)"
    )
    summary_path = out / "summary.json"
    files.append(summary_path)
    summary["files"] = [str(f) for f in files]
    summary_path.write_text(json.dumps(summary, indent=1) + "\n")
    summary["report"] = report
    return summary

"""A picture of one sequence: the floor plan and path, the field along it, the yaw drift."""
from __future__ import annotations

from pathlib import Path

import numpy as np

from firmware_io.recording import Recording
from firmware_io.rotations import quat_about_z, quat_rotate, quat_yaw, wrap_angle
from sim.buildings import BUILDINGS, get_building


def path_in_building(recording: Recording) -> np.ndarray | None:
    """Ground-truth positions (N, 2) in the building frame, for simulated sequences."""
    pose = recording.info.get("start_pose_w")
    if recording.groundtruth is None or pose is None:
        return None
    pos = quat_rotate(quat_about_z(pose["nav_yaw_offset_rad"]), recording.groundtruth.pos_m)
    return pos[:, :2] + np.array([pose["x_m"], pose["y_m"]])


def plot_sequence(recording: Recording, out: Path | str, title: str = "") -> Path:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, 3, figsize=(18, 5.5), gridspec_kw={"width_ratios": [1.4, 1, 1]})
    t = recording.t_s - recording.t_s[0]
    ax = axes[0]
    building = recording.info.get("building")
    path_w = path_in_building(recording)
    if building in BUILDINGS and path_w is not None:
        plan = get_building(building).plan
        ax.imshow(plan.occupancy, origin="lower", cmap="Greys_r", extent=(0, plan.width_m, 0, plan.height_m), alpha=0.6)
        ax.plot(path_w[:, 0], path_w[:, 1], lw=0.8, color="tab:blue")
        ax.plot(path_w[0, 0], path_w[0, 1], "o", color="tab:green", label="start")
        ax.set_title(f"Building {building}: ground truth ({recording.info.get('distance_m', 0):.0f} m)")
        ax.legend(loc="upper right")
    elif recording.groundtruth is not None:
        pos = recording.groundtruth.pos_m
        ax.plot(pos[:, 0], pos[:, 1], lw=0.8)
        ax.set_title("ground truth, navigation frame")
    ax.set_aspect("equal")
    ax.set_xlabel("x (m)")
    ax.set_ylabel("y (m)")

    ax = axes[1]
    if recording.has_magnetometer:
        ax.plot(t, np.linalg.norm(recording.mag_uT, axis=1), lw=0.5)
        ax.set_ylabel("|m| (uT), sensor reading")
    else:
        ax.text(0.5, 0.5, "no magnetometer", ha="center", transform=ax.transAxes)
    ax.set_xlabel("time (s)")
    ax.set_title("magnetic field magnitude along the path")

    ax = axes[2]
    if recording.groundtruth is not None:
        diff = wrap_angle(quat_yaw(recording.quat_wxyz) - quat_yaw(recording.groundtruth.quat_wxyz))
        drift = np.degrees(wrap_angle(diff - diff[0]))
        ax.plot(t, drift, lw=0.8)
        ax.set_ylabel("onboard yaw - true yaw (deg)")
    ax.set_xlabel("time (s)")
    ax.set_title("onboard-yaw drift")
    fig.suptitle(title)
    fig.tight_layout()
    out = Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out, dpi=110)
    plt.close(fig)
    return out

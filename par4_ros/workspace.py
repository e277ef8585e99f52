"""Workspace scan: reachability and the internal-singularity margin over a grid, drawn as a PNG.

The paper (Nabat et al. 2005, after eq. 16) claims that with the motors at 90 degrees the D_ijk
condition "remains always true ... scanning the whole workspace". The scan checks that for the
configured geometry and shows where the normalised margin max |D_ijk| is smallest.

`par4-workspace --output workspace.png` (no ROS needed).
"""
from __future__ import annotations

import argparse
import math
import sys
from dataclasses import dataclass
from typing import Optional, Sequence

import numpy as np

from .codes import Code
from .kinematics import Par4Kinematics
from .model import Par4Model


@dataclass(frozen=True)
class WorkspaceScan:
    x: np.ndarray       # (nx,) m
    y: np.ndarray       # (ny,) m
    z: np.ndarray       # (nz,) m
    phi: np.ndarray     # (nphi,) rad
    code: np.ndarray    # (nx, ny, nz, nphi) IK codes
    margin: np.ndarray  # (nx, ny, nz, nphi) normalised internal-singularity margin, NaN without IK
    threshold: float

    @property
    def feasible(self) -> np.ndarray:
        """IK exists with the joints in range (SUCCESS, or SINGULAR: the pose exists, it is just not usable)."""
        return np.isin(self.code, (Code.SUCCESS, Code.SINGULAR))

    @property
    def usable(self) -> np.ndarray:
        return self.code == Code.SUCCESS

    def margin_min_over_phi(self) -> np.ndarray:
        """(nx, ny, nz): smallest margin over the yaw samples among feasible poses (NaN if none)."""
        values = np.where(self.feasible, self.margin, np.nan)
        with np.errstate(all="ignore"):
            out = np.nanmin(np.where(np.isnan(values), np.inf, values), axis=3)
        return np.where(np.isinf(out), np.nan, out)

    def smallest_margin(self) -> tuple[float, np.ndarray]:
        """The smallest margin over all feasible poses and its pose (x, y, z, phi)."""
        values = np.where(self.feasible, self.margin, np.inf)
        if not np.isfinite(values).any():
            return math.nan, np.full(4, np.nan)
        index = np.unravel_index(np.argmin(values), values.shape)
        pose = np.array([self.x[index[0]], self.y[index[1]], self.z[index[2]], self.phi[index[3]]])
        return float(values[index]), pose

    def summary(self) -> dict:
        margin, where = self.smallest_margin()
        feasible = self.feasible
        return {
            "poses": int(self.code.size),
            "feasible_fraction": float(feasible.mean()),
            "usable_fraction": float(self.usable.mean()),
            "unreachable_fraction": float((self.code == Code.UNREACHABLE).mean()),
            "joint_limits_fraction": float((self.code == Code.JOINT_LIMITS).mean()),
            "singular_fraction": float((self.code == Code.SINGULAR).mean()),
            "margin_min": margin,
            "margin_min_pose": where.tolist(),
            "margin_median": float(np.median(self.margin[feasible])) if feasible.any() else math.nan,
            "below_threshold": int((feasible & (self.margin < self.threshold)).sum()),
            "threshold": self.threshold,
        }


def scan(kin: Optional[Par4Kinematics] = None, x: Optional[Sequence[float]] = None,
         y: Optional[Sequence[float]] = None, z: Optional[Sequence[float]] = None,
         phi: Optional[Sequence[float]] = None, resolution: int = 41, phi_steps: int = 9) -> WorkspaceScan:
    """IK over the grid x * y * z * phi (defaults: a box around the reach of the configured geometry)."""
    kin = kin if kin is not None else Par4Kinematics(Par4Model.load())
    g = kin.model.geometry
    half_width = g.base_radius + g.arm_length
    reach = g.arm_length + g.forearm_length
    x = np.linspace(-half_width, half_width, resolution) if x is None else np.asarray(x, dtype=float)
    y = np.linspace(-half_width, half_width, resolution) if y is None else np.asarray(y, dtype=float)
    z = np.linspace(-reach, -0.3 * reach, resolution) if z is None else np.asarray(z, dtype=float)
    phi = np.linspace(-kin.max_yaw, kin.max_yaw, phi_steps) if phi is None else np.asarray(phi, dtype=float)
    grid = np.stack(np.meshgrid(x, y, z, phi, indexing="ij"), axis=-1)
    ik = kin.inverse(grid.reshape(-1, 4))
    shape = grid.shape[:4]
    return WorkspaceScan(x, y, z, phi, ik.code.reshape(shape), ik.margin.reshape(shape), kin.margin_threshold)


def draw(result: WorkspaceScan, path, z_slice: Optional[float] = None, title: str = "") -> None:
    """PNG: margin (min over yaw) in a horizontal slice and in the vertical plane y = 0, and the margin
    distribution; the smallest margin is marked."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    margin_xyz = result.margin_min_over_phi()
    all_phi = result.usable.all(axis=3)
    smallest, where = result.smallest_margin()
    if z_slice is None:
        # The height with the most positions usable at every yaw: the heart of the workspace.
        z_slice = float(result.z[np.argmax(all_phi.sum(axis=(0, 1)))])
    iz = int(np.argmin(np.abs(result.z - z_slice)))
    iy = int(np.argmin(np.abs(result.y)))
    fig, axes = plt.subplots(1, 3, figsize=(17, 5.6), layout="constrained")
    extent_xy = [result.x[0], result.x[-1], result.y[0], result.y[-1]]
    image = axes[0].imshow(margin_xyz[:, :, iz].T, origin="lower", extent=extent_xy, vmin=0, vmax=1,
                           cmap="viridis", aspect="equal")
    if all_phi[:, :, iz].any() and not all_phi[:, :, iz].all():
        axes[0].contour(result.x, result.y, all_phi[:, :, iz].T.astype(float), levels=[0.5], colors="white",
                        linewidths=1.0)
    axes[0].set_title(f"z = {result.z[iz]:.3f} m: min margin over yaw\n(white: usable for every yaw)")
    axes[0].set_xlabel("x (m)")
    axes[0].set_ylabel("y (m)")
    extent_xz = [result.x[0], result.x[-1], result.z[0], result.z[-1]]
    axes[1].imshow(margin_xyz[:, iy, :].T, origin="lower", extent=extent_xz, vmin=0, vmax=1, cmap="viridis",
                   aspect="equal")
    axes[1].axhline(result.z[iz], color="white", linestyle=":", linewidth=0.8)
    axes[1].set_title(f"y = {result.y[iy]:.3f} m: min margin over yaw")
    axes[1].set_xlabel("x (m)")
    axes[1].set_ylabel("z (m)")
    if math.isfinite(smallest):  # mark the smallest margin where the panel contains it
        if abs(where[2] - result.z[iz]) < 1e-12:
            axes[0].plot(where[0], where[1], "rx", markersize=10, mew=2)
        if abs(where[1] - result.y[iy]) < 1e-12:
            axes[1].plot(where[0], where[2], "rx", markersize=10, mew=2)
    fig.colorbar(image, ax=axes[1], shrink=0.9, label="normalised margin max |D_ijk| (eq. 16)")
    feasible = result.margin[result.feasible]
    axes[2].hist(feasible, bins=50, range=(0, 1), color="tab:blue")
    axes[2].axvline(result.threshold, color="tab:red", linestyle="--", label=f"threshold {result.threshold:.2f}")
    axes[2].set_xlabel("margin")
    axes[2].set_ylabel("feasible poses")
    axes[2].set_title(f"smallest margin {smallest:.3f} at\n"
                      f"({where[0]:.3f}, {where[1]:.3f}, {where[2]:.3f} m, yaw {where[3]:.2f} rad)")
    axes[2].legend()
    fig.suptitle(title or f"Par4 workspace scan: {result.code.size} poses, "
                 f"{100 * result.feasible.mean():.1f} % feasible (IK within joint limits)")
    fig.savefig(path, dpi=100)
    plt.close(fig)


def main(argv: Optional[list[str]] = None) -> int:
    parser = argparse.ArgumentParser(description="Scan the Par4 workspace: reachability and the "
                                                 "internal-singularity margin, drawn as a PNG")
    parser.add_argument("--output", default="workspace.png", help="PNG to write")
    parser.add_argument("--config", default=None, help="par4.yaml to use (default: the installed one)")
    parser.add_argument("--resolution", type=int, default=41, help="grid points along x, y and z")
    parser.add_argument("--phi-steps", type=int, default=9, help="yaw samples in [-rho theta_max, +]")
    parser.add_argument("--z", type=float, default=None, help="height of the horizontal slice (m)")
    args = parser.parse_args(argv)
    if args.resolution < 2 or args.phi_steps < 1:
        parser.error("--resolution must be >= 2 and --phi-steps >= 1")
    try:
        kin = Par4Kinematics(Par4Model.load(args.config))
    except ValueError as error:
        print(f"par4-workspace: {error}", file=sys.stderr)
        return 2
    result = scan(kin, resolution=args.resolution, phi_steps=args.phi_steps)
    draw(result, args.output, z_slice=args.z)
    for key, value in result.summary().items():
        print(f"{key}: {value}")
    print(f"wrote {args.output}")
    return 0


if __name__ == "__main__":
    sys.exit(main())

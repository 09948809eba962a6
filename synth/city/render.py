"""PNG pictures of a synthetic city, for looking at it.

- ``city_top.png``: the ALS points rasterised at 0.5 m (highest point per pixel): buildings coloured
  by height above the terrain, vegetation green, other (cars/poles/fences) blue, ground shaded grey by
  elevation; walks overlaid in red, scan starts as dots; new buildings (ground epoch only) cyan ×,
  demolished ones (ALS only) magenta +.
- ``submap_<scan_id>.png``: one ground submap over its 100 m ALS tile: (left) top view, ALS grey
  and ground scan red; (middle) the ground scan seen from the sensor (pinhole, forward hemisphere,
  coloured by range); (right) the ALS points of the same place seen from the same pose.
"""

from __future__ import annotations

import csv
from pathlib import Path

import numpy as np

from synth.city.als import AlsPoints
from synth.city.layout import CityPlan


def _city_image(plan: CityPlan, als: AlsPoints, res: float) -> np.ndarray:
    """RGB ``(H, W, 3)`` float image of the ALS DSM, north up."""
    import matplotlib

    s = plan.size_m
    n = int(np.ceil(s / res))
    x, y, z = als.xyz[:, 0].astype(np.float64), als.xyz[:, 1].astype(np.float64), als.xyz[:, 2].astype(np.float64)
    ix = np.clip((x / res).astype(np.int64), 0, n - 1)
    iy = np.clip((y / res).astype(np.int64), 0, n - 1)
    pix = iy * n + ix
    order = np.lexsort((z, pix))
    last = np.r_[pix[order][1:] != pix[order][:-1], True]
    top = order[last]
    hag = z[top] - plan.terrain.height(x[top], y[top])
    cls = als.classification[top]
    rgb = np.zeros((len(top), 3))
    zg = z[top]
    g = (zg - zg.min()) / max(np.ptp(zg), 1e-6)
    rgb[:] = (0.55 + 0.35 * g)[:, None]
    b = cls == 6
    rgb[b] = matplotlib.colormaps["plasma"](np.clip(hag[b] / 60.0, 0, 1))[:, :3]
    v = cls == 5
    rgb[v] = np.stack([0.1 + 0.1 * np.clip(hag[v] / 10, 0, 1), 0.45 + 0.35 * np.clip(hag[v] / 12, 0, 1),
                       0.1 * np.ones(v.sum())], 1)
    rgb[cls == 1] = (0.2, 0.4, 0.95)
    img = np.ones((n * n, 3))
    img[pix[top]] = rgb
    return img.reshape(n, n, 3)[::-1]


def render_city(out_dir: Path, *, plan: CityPlan, als: AlsPoints, origin: tuple[float, float],
                scan_id: str | None = None, base_elevation_m: float = 0.0) -> list[Path]:
    """Write ``city_top.png`` and one ``submap_<scan>.png`` into ``out_dir``; returns their paths."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from indexer.io import read_point_cloud

    out_dir = Path(out_dir)
    s = plan.size_m
    res = max(0.5 if s <= 1200 else s / 2400, 1.3 / np.sqrt(max(als.xyz.shape[0] / s**2, 1e-6)))
    img = _city_image(plan, als, res)
    fig, ax = plt.subplots(figsize=(10, 10), dpi=110)
    ax.imshow(img, extent=(0, s, 0, s), interpolation="nearest")
    for name, w in plan.walks.items():
        ax.plot(w[:, 0], w[:, 1], "-", color="red", lw=1.2)
        ax.plot(w[0, 0], w[0, 1], "o", color="red", ms=4)
        ax.text(w[0, 0], w[0, 1], f" {name}", color="red", fontsize=8)
    for c in plan.changes:
        if c["type"] == "building_new":
            ax.plot(c["x"], c["y"], "x", color="cyan", ms=10, mew=2)
        elif c["type"] == "building_removed":
            ax.plot(c["x"], c["y"], "+", color="magenta", ms=12, mew=2)
    ax.set_title(f"synthetic city: ALS DSM ({res:.2f} m) + walks; origin {origin[0]:.0f} E {origin[1]:.0f} N")
    ax.set_xlabel("x (m east of SW corner)")
    ax.set_ylabel("y (m north)")
    p1 = out_dir / "city_top.png"
    fig.savefig(p1, bbox_inches="tight")
    plt.close(fig)
    paths = [p1]

    poses = list(csv.DictReader(open(out_dir / "ground" / "poses.csv")))
    if not poses:
        return paths
    row = next((r for r in poses if r["scan_id"] == scan_id), poses[len(poses) // 3])
    pc = read_point_cloud(out_dir / row["file"])
    loc = pc.xyz
    yaw = float(row["yaw_rad"])
    cx, cy, cz = (float(row["easting"]) - origin[0], float(row["northing"]) - origin[1],
                  float(row["z"]) - base_elevation_m)
    c, sn = np.cos(yaw), np.sin(yaw)
    wx = cx + c * loc[:, 0] - sn * loc[:, 1]
    wy = cy + sn * loc[:, 0] + c * loc[:, 1]
    a = als.xyz.astype(np.float64)
    inbox = (np.abs(a[:, 0] - cx) <= 50) & (np.abs(a[:, 1] - cy) <= 50)
    a = a[inbox]
    fig, axs = plt.subplots(1, 3, figsize=(21, 7), dpi=100)
    axs[0].scatter(a[:, 0] - cx, a[:, 1] - cy, s=0.3, c="0.45", lw=0, label=f"ALS 100 m tile ({len(a)} pts)")
    gb = (np.abs(wx - cx) <= 60) & (np.abs(wy - cy) <= 60)
    axs[0].scatter(wx[gb] - cx, wy[gb] - cy, s=0.3, c="red", lw=0, alpha=0.6, label=f"ground scan ({len(loc)} pts)")
    axs[0].arrow(0, 0, 5 * c, 5 * sn, width=0.6, color="blue")
    axs[0].set_xlim(-60, 60)
    axs[0].set_ylim(-60, 60)
    axs[0].set_aspect("equal")
    axs[0].legend(loc="upper right", markerscale=20)
    axs[0].set_title(f"{row['scan_id']}: top view, metres from the sensor (E/N)")
    # views from the sensor
    al = np.stack([c * (a[:, 0] - cx) + sn * (a[:, 1] - cy), -sn * (a[:, 0] - cx) + c * (a[:, 1] - cy),
                   a[:, 2] - cz], 1)
    for axx, pts, title in ((axs[1], loc, "ground scan from the sensor (forward)"),
                            (axs[2], al, "ALS points from the same pose")):
        f = pts[:, 0] > 1.0
        p = pts[f]
        rng_ = np.linalg.norm(p, axis=1)
        u, v = -p[:, 1] / p[:, 0], p[:, 2] / p[:, 0]
        k = (np.abs(u) < 1.5) & (np.abs(v) < 1.0)
        o = np.argsort(-rng_[k])
        axx.scatter(u[k][o], v[k][o], s=0.4, c=rng_[k][o], cmap="turbo", vmin=0, vmax=60, lw=0)
        axx.set_xlim(-1.5, 1.5)
        axx.set_ylim(-1.0, 1.0)
        axx.set_aspect("equal")
        axx.set_title(title)
    p2 = out_dir / f"submap_{row['scan_id']}.png"
    fig.savefig(p2, bbox_inches="tight")
    plt.close(fig)
    paths.append(p2)
    return paths

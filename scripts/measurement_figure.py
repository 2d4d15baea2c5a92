#!/usr/bin/env python
"""Draw the measurement definitions of ``formats.measure`` on the shipped default body (docs/measurements.png).

    python scripts/measurement_figure.py [--asset default] [--out docs/measurements.png]

Front and side views of the mean body (heading-normalised as ``measure.measurements`` does): the section
of every girth (the loop the definition selects, and for the thigh the half that is kept), the landmarks
of the lengths and breadths, the crotch point, and each value.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

import formats  # noqa: E402
from formats import measure  # noqa: E402
from formats.measure import heading_transform  # noqa: E402
from formats.sections import MeshSections  # noqa: E402


def section_points(sections, v, origin, normal, hint, keep_x=None):
    normal = normal / np.linalg.norm(normal)
    loop = sections.loop(v, origin, normal, hint)
    e1, e2 = measure._plane_basis(normal)
    pts = origin + loop.points_2d[:, :1] * e1 + loop.points_2d[:, 1:] * e2
    if keep_x is not None:
        pts = pts[keep_x[0] * (pts[:, 0] - keep_x[1]) >= 0]
    return pts


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--asset", default="default")
    ap.add_argument("--out", type=Path, default=REPO / "docs" / "measurements.png")
    args = ap.parse_args(argv)
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    asset = formats.load_asset(args.asset)
    names = [str(n) for n in asset.landmark_names]
    v0 = asset.mean_vertices.astype(np.float64)
    lm0 = dict(zip(names, asset.landmarks_of(v0)))
    rot, shift = heading_transform(lm0)
    v = v0 @ rot.T + shift
    L = {n: p @ rot.T + shift for n, p in lm0.items()}
    sections = MeshSections(asset.faces)
    values = measure.measurements(v0, lm0, sections)
    P = measure.PARAMETERS
    up = np.array([0.0, 0.0, 1.0])
    mid_asis = (L["asis_l"] + L["asis_r"]) / 2
    back = mid_asis + [0, P["torso_hint_back_m"], 0]
    z_o, z_s = L["omphalion"][2], L["suprasternale"][2]
    troch_z = (L["trochanterion_l"][2] + L["trochanterion_r"][2]) / 2
    base = (L["cervicale"] + L["suprasternale"]) / 2
    neck_o = base + P["neck_fraction"] * (L["vertex"] - base)
    crotch = measure.crotch_point(v, asset.faces, (L["trochanterion_l"][:2] + L["trochanterion_r"][:2]) / 2)
    loops = {
        "neck_girth": section_points(sections, v, neck_o, L["vertex"] - base, neck_o),
        "chest_girth": section_points(sections, v, [0, 0, z_o + P["chest_fraction"] * (z_s - z_o)], up,
                                      np.append(base[:2], z_o + P["chest_fraction"] * (z_s - z_o))),
        "waist_girth": section_points(sections, v, [0, 0, z_o], up, np.append(back[:2], z_o)),
        "hip_girth": section_points(sections, v, [0, 0, (mid_asis[2] + troch_z) / 2], up,
                                    np.append(back[:2], (mid_asis[2] + troch_z) / 2)),
    }
    zt = crotch[2] - P["thigh_below_crotch_m"]
    loops["thigh_girth"] = section_points(sections, v, [0, 0, zt], up,
                                          np.append((crotch[:2] + L["trochanterion_l"][:2]) / 2, zt), (1.0, crotch[0]))
    mid_arm = (L["acromion_l"] + L["radiale_l"]) / 2
    loops["upper_arm_girth"] = section_points(sections, v, mid_arm, L["radiale_l"] - L["acromion_l"], mid_arm)

    fig, axes = plt.subplots(1, 2, figsize=(12, 9))
    colours = plt.cm.tab10(np.linspace(0, 1, 10))
    for ax, (i, j), title in ((axes[0], (0, 2), "front (subject's left on the right)"), (axes[1], (1, 2), "side (facing left)")):
        ax.scatter(v[:, i], v[:, j], s=0.4, c="0.8")
        for k, (name, pts) in enumerate(loops.items()):
            ax.plot(pts[:, i], pts[:, j], ".", ms=2.5, color=colours[k], label=f"{name} {1000 * values[name]:.0f} mm")
        for s in ("l",):
            path = np.array([L[f"acromion_{s}"], L[f"radiale_{s}"], L[f"stylion_{s}"]])
            ax.plot(path[:, i], path[:, j], "-o", color=colours[6], ms=3, label=f"arm_length {1000 * values['arm_length']:.0f} mm" if i == 0 else None)
        ax.plot([L["acromion_l"][i], L["acromion_r"][i]], [L["acromion_l"][j], L["acromion_r"][j]], "-o", color=colours[7], ms=3,
                label=f"biacromial_breadth {1000 * values['biacromial_breadth']:.0f} mm" if i == 0 else None)
        floor = v[:, 2].min()
        x0 = v[:, i].min() - 0.16
        for k, (name, z) in enumerate((("stature", v[:, 2].max()), ("crotch_height", crotch[2]),
                                       ("trochanterion_height", troch_z))):
            x = x0 + 0.05 * k
            ax.plot([x, x], [floor, z], "-", marker="_", ms=8, color=colours[(8 - k) % 10])
            if i == 0:
                ax.text(x - 0.01, z + 0.01, f"{name}\n{1000 * values[name]:.0f} mm", fontsize=7, ha="right",
                        color=colours[(8 - k) % 10])
        ax.plot(crotch[i], crotch[j], "kx", ms=8, label="crotch point" if i == 0 else None)
        ax.set_aspect("equal")
        ax.set_title(title)
        ax.set_xlabel("m")
    axes[0].legend(loc="upper right", fontsize=7)
    fig.suptitle(f"statbody measurements on the mean body of {asset.metadata.get('name', 'the asset')} "
                 f"(volume {values['volume']:.1f} L); definitions in docs/measurements.md")
    fig.tight_layout()
    fig.savefig(args.out, dpi=90)
    print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())

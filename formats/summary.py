"""Human-readable summaries and validation reports of asset files (used by ``statbody info|validate``)."""

from __future__ import annotations

import numpy as np

from .asset import BodyAsset
from .io import load_asset, resolve_asset_path
from .validate import AssetError


def validate_files(paths: list[str]) -> list[dict]:
    """Validate each asset file; one ``{"path", "ok", "problems"}`` entry per file (never raises)."""
    report = []
    for raw in paths:
        path = resolve_asset_path(raw)
        problems: list[str] = []
        try:
            asset = load_asset(path)
            if path.suffix.lower() in (".usd", ".usda", ".usdc"):
                from .usd import usd_validation_errors

                problems += [f"USD validation: {e}" for e in usd_validation_errors(path)]
            del asset
        except AssetError as exc:
            problems += exc.problems
        except OSError as exc:
            problems.append(f"cannot read: {exc}")
        report.append({"path": str(path), "ok": not problems, "problems": problems})
    return report


def stature(vertices: np.ndarray) -> float:
    """Stature (m) of rest-posture vertices (k, 3): vertical extent."""
    return float(vertices[:, 2].max() - vertices[:, 2].min())


def asset_summary(asset: BodyAsset) -> dict:
    """Counts, versions, variance, stature range at +-3 sigma of each component, skeleton, provenance."""
    meta = asset.metadata
    cum = np.cumsum(asset.explained_variance_ratio)
    stature_range = []
    for i in range(asset.n_components):
        b = np.zeros((2, asset.n_components))
        b[:, i] = (-3.0, 3.0)
        v = asset.shaped_vertices(b)
        stature_range.append([round(stature(v[0]), 4), round(stature(v[1]), 4)])
    parents = asset.joint_parents
    return {
        "name": meta.get("name"),
        "asset_version": meta.get("asset_version"),
        "format_version": meta.get("format_version"),
        "creator": meta.get("creator"),
        "created": meta.get("created"),
        "license": meta.get("license"),
        "units": meta.get("units"),
        "up_axis": meta.get("up_axis"),
        "forward_axis": meta.get("forward_axis"),
        "vertices": asset.n_vertices,
        "faces": int(asset.faces.shape[0]),
        "components": asset.n_components,
        "explained_variance_cumulative": [round(float(x), 4) for x in cum],
        "mean_stature_m": round(stature(asset.mean_vertices.astype(float)), 4),
        "stature_m_at_minus3_plus3_sigma": stature_range,
        "joints": [
            {"name": str(n), "parent": None if p < 0 else str(asset.joint_names[p])}
            for n, p in zip(asset.joint_names, parents)
        ],
        "skin_influences_per_vertex": int(asset.skin_joint_indices.shape[1]),
        "landmarks": [str(x) for x in asset.landmark_names],
        "sources": len(meta.get("sources", [])),
        "checksum": meta.get("checksum"),
    }


def format_summary(s: dict) -> str:
    """The summary as aligned text."""
    lines = [
        f"{s['name']}  asset {s['asset_version']}  (format {s['format_version']}, {s['creator']}, {s['created']})",
        f"license {s['license']}; units {s['units']}, up {s['up_axis']}, facing {s['forward_axis']}",
        f"mesh: {s['vertices']} vertices, {s['faces']} faces; mean stature {s['mean_stature_m']:.3f} m",
        f"shape: {s['components']} components, cumulative explained variance "
        + " ".join(f"{x:.3f}" for x in s["explained_variance_cumulative"]),
    ]
    for i, (lo, hi) in enumerate(s["stature_m_at_minus3_plus3_sigma"]):
        lines.append(f"  pc{i:02d}: stature {lo:.3f} m at -3 sigma, {hi:.3f} m at +3 sigma")
    lines.append(f"skeleton: {len(s['joints'])} joints, {s['skin_influences_per_vertex']} skin influences per vertex")
    lines += [f"  {j['name']:<14} <- {j['parent'] or '(root)'}" for j in s["joints"]]
    lines.append(f"landmarks ({len(s['landmarks'])}): {', '.join(s['landmarks'])}")
    lines.append(f"built from {s['sources']} source scan(s); checksum {s['checksum']}")
    return "\n".join(lines)

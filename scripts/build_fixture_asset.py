"""TEST FIXTURE (interim): a body asset from the dev set's *ground-truth* meshes, not from the pipeline.

Used only until `statbody build` produces the shipped default asset from the raw dev scans. The ground
truth already shares one topology, so registration is skipped: the meshes are aligned (yaw + translation),
resampled onto a ~3000-vertex decimated mean, and fed to the real PCA / joint / skinning code.

    python scripts/build_fixture_asset.py [--out formats/data/default_body.npz] [--overwrite]
"""

from __future__ import annotations

import argparse
import datetime
import hashlib
from pathlib import Path

import igl
import numpy as np
import pymeshlab

from formats.asset import BodyAsset
from formats.npz import write_npz
from shapemodel import joints as jr
from shapemodel import skeleton, skinning
from shapemodel.pca import fit_pca

SHARED = Path(__file__).resolve().parents[2] / "shared" / "bodyscans" / "dev"


def yaw_align(v: np.ndarray, lm: dict) -> np.ndarray:
    """Rotate about Z so the subject's left is +X, pelvis at x = y = 0, lowest point at z = 0."""
    left = sum(lm[f"{n}_l"] - lm[f"{n}_r"] for n in ("acromion", "asis", "trochanterion"))
    a = np.arctan2(left[1], left[0])
    c, s = np.cos(-a), np.sin(-a)
    R = np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]])
    mid = (lm["asis_l"] + lm["asis_r"]) / 2
    out = (v - [mid[0], mid[1], 0]) @ R.T
    out[:, 2] -= out[:, 2].min()
    return out


def procrustes_yaw(src: np.ndarray, dst: np.ndarray) -> np.ndarray:
    """Best rotation about Z + horizontal translation of src (k, 3) onto dst (k, 3)."""
    cs, cd = src[:, :2].mean(0), dst[:, :2].mean(0)
    a, b = src[:, :2] - cs, dst[:, :2] - cd
    u, _, vt = np.linalg.svd(a.T @ b)
    r = (u @ vt).T
    if np.linalg.det(r) < 0:
        vt[-1] *= -1
        r = (u @ vt).T
    out = src.copy()
    out[:, :2] = a @ r.T + cd
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--out", default=str(Path(__file__).resolve().parents[1] / "formats" / "data" / "default_body.npz"))
    ap.add_argument("--vertices", type=int, default=3000)
    ap.add_argument("--components", type=int, default=11)
    ap.add_argument("--overwrite", action="store_true")
    args = ap.parse_args()

    files = sorted((SHARED / "gt").glob("*.npz"))
    meshes, lms, sources = [], [], []
    for f in files:
        with np.load(f, allow_pickle=False) as d:
            v = d["vertices"].astype(np.float64) / 1000.0
            faces = d["faces"].astype(np.int64)
            names = [str(x) for x in d["landmark_names"]]
            lm_idx = d["landmark_vertex"]
        lm = {n: v[i] for n, i in zip(names, lm_idx)}
        meshes.append(yaw_align(v, lm))
        sources.append({"id": f.stem, "file": f"gt/{f.name}", "sha256": hashlib.sha256(f.read_bytes()).hexdigest()})
    X = np.stack(meshes)
    for _ in range(3):
        ref = X.mean(0)
        X = np.stack([procrustes_yaw(x, ref) for x in X])
    mean_gt = X.mean(0)

    ms = pymeshlab.MeshSet()
    ms.add_mesh(pymeshlab.Mesh(mean_gt, faces))
    ms.meshing_decimation_quadric_edge_collapse(targetfacenum=2 * args.vertices - 4, preservenormal=True, preservetopology=True, qualitythr=0.5)
    ms.meshing_remove_unreferenced_vertices()
    tm = ms.current_mesh()
    tv, tf = tm.vertex_matrix(), tm.face_matrix().astype(np.int64)
    _, fid, _ = igl.point_mesh_squared_distance(tv, mean_gt, faces)
    bary = igl.barycentric_coordinates(tv, *(mean_gt[faces[fid, c]] for c in range(3)))
    R = X[:, faces[fid], :]  # (N, k, 3, 3)
    regs = np.einsum("nkcx,kc->nkx", R, bary)

    # template landmarks as face + barycentrics on the template
    lm_points = mean_gt[lm_idx]
    _, lfid, _ = igl.point_mesh_squared_distance(lm_points, tv, tf)
    lbary = np.clip(igl.barycentric_coordinates(lm_points, *(tv[tf[lfid, c]] for c in range(3))), 0.0, None)
    lbary /= lbary.sum(axis=1, keepdims=True)

    def landmarks_on(v):
        return {n: (v[tf[lfid[i]]] * lbary[i][:, None]).sum(0) for i, n in enumerate(names)}

    pca = fit_pca(regs, n_components=args.components)
    rule = np.stack([jr.rule_joints(r, tf, landmarks_on(r))[0] for r in regs])
    indptr, indices, weights = jr.fit_regressor(regs, rule)
    Rm = np.zeros((len(skeleton.JOINT_NAMES), tv.shape[0]))
    for j in range(len(skeleton.JOINT_NAMES)):
        Rm[j, indices[indptr[j]:indptr[j + 1]]] = weights[indptr[j]:indptr[j + 1]]
    err = np.linalg.norm(np.einsum("jk,nkx->njx", Rm, regs) - rule, axis=-1)
    print(f"regressor vs rule joints over {len(regs)} shapes: mean {1000 * err.mean():.1f} mm, max {1000 * err.max():.1f} mm")
    for j, n in enumerate(skeleton.JOINT_NAMES):
        print(f"  {n:<12} mean {1000 * err[:, j].mean():5.1f} mm  max {1000 * err[:, j].max():5.1f} mm")

    mean = pca.mean
    jm = Rm @ mean
    _, ends = jr.rule_joints(mean, tf, landmarks_on(mean))
    end_idx = {skeleton.JOINT_NAMES.index(n): p for n, p in ends.items()}
    orient = skeleton.rest_orientations(jm, ends)
    si, sw = skinning.heat_weights(mean, tf, jm, skeleton.JOINT_PARENTS, end_idx, max_influences=4)

    asset = BodyAsset(
        mean_vertices=mean.astype(np.float32), faces=tf.astype(np.int32), components=pca.components.astype(np.float32),
        variances=pca.variances, explained_variance_ratio=pca.explained_variance_ratio, total_variance=pca.total_variance,
        joint_names=np.array(skeleton.JOINT_NAMES), joint_parents=skeleton.JOINT_PARENTS,
        joint_orientations=orient.astype(np.float32), joint_dof_limits=skeleton.dof_limits(),
        regressor_indptr=indptr, regressor_indices=indices, regressor_weights=weights,
        skin_joint_indices=si, skin_joint_weights=sw,
        landmark_names=np.array(names), landmark_faces=lfid.astype(np.int32), landmark_barycentrics=lbary.astype(np.float32),
        metadata={
            "name": "statbody-fixture", "asset_version": "0.0.1", "license": "CC0-1.0",
            "description": "TEST FIXTURE: PCA over the dev ground-truth meshes (not the statbody pipeline); "
                           "replaced by the real build of the dev scans",
            "created": datetime.datetime.now(datetime.timezone.utc).isoformat(timespec="seconds"),
            "creator": "statbody scripts/build_fixture_asset.py", "sources": sources,
            "build_parameters": {"vertices": args.vertices, "components": args.components},
        },
    )
    write_npz(asset, args.out, overwrite=args.overwrite)
    print(f"wrote {args.out}: {tv.shape[0]} vertices, {pca.components.shape[0]} components "
          f"({pca.explained_variance_ratio.sum():.3f} of the variance)")


if __name__ == "__main__":
    main()

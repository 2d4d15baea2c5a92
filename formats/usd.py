"""Read and write the asset as USD (UsdSkel): a full statbody asset that DCC tools import as a rigged body.

Layout (prim paths and attribute names are documented in ``docs/asset-format.md``)::

    /Body                SkelRoot, kind=component, defaultPrim; statbody:* attributes (the asset data
                         that UsdSkel has no place for: PCA directions, eigenvalues, regressor, ...)
    /Body/Skeleton       Skeleton: joints (paths whose leaf names are the joint names), world-space
                         bindTransforms = [joint_orientations | rest joint centre], local restTransforms
    /Body/Mesh           Mesh with SkelBindingAPI: points = mean shape, skin weights as
                         primvars:skel:jointIndices/jointWeights (vertex interpolation), identity
                         geomBindTransform, skel:blendShapes = pc00, pc01, ... and their targets
    /Body/Mesh/pc00 ...  BlendShape per PCA component, offsets = sqrt(lambda_i) e_i (+1 sigma)
    /Body/Motion         SkelAnimation (only in files from ``write_usd_animation``)

Stage metadata: upAxis Z, metersPerUnit 1 (asset frame: metres, right-handed, +Z up, facing -Y).
Every value needed to rebuild the ``BodyAsset`` bit for bit is stored (float32 arrays stay float32),
so ``read_usd`` verifies the content checksum. ``read_usd`` treats the file as untrusted: a layer that
composes anything (sublayers, references, payloads, inherits, specializes, variants, value clips) or
holds asset paths is refused before a stage is built, so no other file is ever opened.
"""

from __future__ import annotations

import json
import re
from pathlib import Path

import numpy as np

from .asset import BodyAsset, asset_arrays, asset_from_arrays, with_checksum
from .atomic import atomic_path
from .motion import motion_arrays
from .validate import AssetError, asset_problems

ROOT = "/Body"
SKELETON = ROOT + "/Skeleton"
MESH = ROOT + "/Mesh"
ANIMATION = ROOT + "/Motion"
NS = "statbody:"
OFFSET_TOL = 1e-6  # m; blend-shape offsets must equal sqrt(lambda_i) e_i to float32 round-off
BIND_TOL = 1e-5  # m; bind-pose joint centres must equal the regressed joints of the bind shape


def component_names(n: int) -> list[str]:
    """Blend-shape / shape-key names of the PCA components: pc00, pc01, ..."""
    return [f"pc{i:02d}" for i in range(n)]


def joint_paths(names, parents) -> list[str]:
    """UsdSkel joint paths ('pelvis', 'pelvis/spine', ...) from names and parent indices (parents first)."""
    paths: list[str] = []
    for name, parent in zip(names, parents):
        paths.append(str(name) if parent < 0 else f"{paths[parent]}/{name}")
    return paths


def bind_matrices(orientations: np.ndarray, centres: np.ndarray) -> np.ndarray:
    """World joint frames (J, 4, 4), column-vector convention: rotation = orientation, translation = centre."""
    m = np.zeros((len(centres), 4, 4))
    m[:, :3, :3] = orientations
    m[:, :3, 3] = centres
    m[:, 3, 3] = 1.0
    return m


def local_matrices(world: np.ndarray, parents: np.ndarray) -> np.ndarray:
    """Parent-relative transforms (..., J, 4, 4) of world transforms (..., J, 4, 4) (roots keep theirs)."""
    par = np.where(parents < 0, 0, parents)
    inv_parent = np.linalg.inv(world[..., par, :, :])
    local = inv_parent @ world
    roots = parents < 0
    local[..., roots, :, :] = world[..., roots, :, :]
    return local


def _usd_matrices(m: np.ndarray):
    """(J, 4, 4) column-convention matrices -> Vt.Matrix4dArray (USD multiplies row vectors)."""
    from pxr import Vt

    return Vt.Matrix4dArray.FromNumpy(np.ascontiguousarray(np.swapaxes(m, -1, -2), dtype=np.float64))


# ------------------------------------------------------------------ writing
def _attr(prim, name: str, type_name, value, doc: str | None = None):
    attr = prim.CreateAttribute(name, type_name, custom=True)
    attr.Set(value)
    if doc:
        attr.SetDocumentation(doc)
    return attr


def build_stage(asset: BodyAsset, bind_shape: np.ndarray | None = None):
    """An in-memory USD stage holding ``asset`` (checksum stamped) as described in the module docstring.

    ``bind_shape`` (t',) sigma: shape whose regressed joints are the skeleton's bind pose (default: the
    mean, i.e. zeros); the mesh points stay the mean shape either way.
    """
    from pxr import Gf, Kind, Sdf, Usd, UsdGeom, UsdSkel, Vt

    asset = with_checksum(asset)
    arrays = asset_arrays(asset)
    problems = asset_problems(arrays, asset.metadata)
    if problems:
        raise AssetError("asset to write", problems)
    meta = asset.metadata
    t, k = asset.n_components, asset.n_vertices
    names = [str(x) for x in asset.joint_names]
    pcs = component_names(t)
    bshape = np.zeros(t) if bind_shape is None else np.asarray(bind_shape, dtype=np.float64)
    bind = bind_matrices(asset.joint_orientations.astype(np.float64), asset.joints_of(asset.shaped_vertices(bshape)))

    stage = Usd.Stage.CreateInMemory("body.usda")
    UsdGeom.SetStageUpAxis(stage, UsdGeom.Tokens.z)
    UsdGeom.SetStageMetersPerUnit(stage, UsdGeom.LinearUnits.meters)
    layer = stage.GetRootLayer()
    layer.documentation = (
        f"{meta.get('name')} {meta.get('asset_version')}: statbody body asset ({meta['schema']} format "
        f"{meta['format_version']}, {meta.get('creator', 'statbody')}). Metres, right-handed, +Z up, "
        "subject facing -Y. Blend shapes pcNN are +1 standard deviation of PCA component NN."
    )
    layer.customLayerData = {
        "statbody:schema": meta["schema"],
        "statbody:formatVersion": meta["format_version"],
        "statbody:assetVersion": str(meta.get("asset_version")),
        "statbody:checksum": meta["checksum"],
    }

    root = UsdSkel.Root.Define(stage, ROOT)
    stage.SetDefaultPrim(root.GetPrim())
    Usd.ModelAPI(root.GetPrim()).SetKind(Kind.Tokens.component)
    rp = root.GetPrim()
    vt = Sdf.ValueTypeNames
    _attr(rp, NS + "metadata", vt.String, json.dumps(meta, sort_keys=True, allow_nan=False),
          "statbody asset metadata (JSON), including format_version and the content checksum")
    _attr(rp, NS + "components", vt.Float3Array, Vt.Vec3fArray.FromNumpy(arrays["components"].reshape(-1, 3)),
          f"PCA directions e_i, unit length, {t} x {k} points in component order (flattened)")
    _attr(rp, NS + "variances", vt.DoubleArray, Vt.DoubleArray.FromNumpy(arrays["variances"]), "PCA eigenvalues, m^2")
    _attr(rp, NS + "explainedVarianceRatio", vt.DoubleArray, Vt.DoubleArray.FromNumpy(arrays["explained_variance_ratio"]))
    _attr(rp, NS + "totalVariance", vt.Double, float(arrays["total_variance"]), "total variance of the training shapes, m^2")
    _attr(rp, NS + "jointDofLimits", vt.FloatArray, Vt.FloatArray.FromNumpy(arrays["joint_dof_limits"].reshape(-1)),
          "per joint, per local axis x,y,z: [min, max] rotation, radians (J x 3 x 2, flattened)")
    _attr(rp, NS + "regressorIndptr", vt.IntArray, Vt.IntArray.FromNumpy(arrays["regressor_indptr"]),
          "joint regressor (J x k, CSR): row pointers")
    _attr(rp, NS + "regressorIndices", vt.IntArray, Vt.IntArray.FromNumpy(arrays["regressor_indices"]),
          "joint regressor: vertex indices")
    _attr(rp, NS + "regressorWeights", vt.FloatArray, Vt.FloatArray.FromNumpy(arrays["regressor_weights"]),
          "joint regressor: weights (each row sums to 1); joints = R @ vertices")
    _attr(rp, NS + "landmarkNames", vt.StringArray, Vt.StringArray([str(x) for x in arrays["landmark_names"]]))
    _attr(rp, NS + "landmarkFaces", vt.IntArray, Vt.IntArray.FromNumpy(arrays["landmark_faces"]))
    _attr(rp, NS + "landmarkBarycentrics", vt.Float3Array, Vt.Vec3fArray.FromNumpy(arrays["landmark_barycentrics"]))
    if "landmark_offsets" in arrays:  # optional (format 1.1)
        _attr(rp, NS + "landmarkOffsets", vt.Float3Array, Vt.Vec3fArray.FromNumpy(arrays["landmark_offsets"]),
              "statbody fit's landmark correction, m, in the rest frame of the body at each landmark")
    _attr(rp, NS + "bindShape", vt.DoubleArray, Vt.DoubleArray.FromNumpy(np.ascontiguousarray(bshape)),
          "shape parameters (sigma) whose regressed joints are the skeleton's bind pose")

    skel = UsdSkel.Skeleton.Define(stage, SKELETON)
    paths = joint_paths(names, asset.joint_parents)
    skel.CreateJointsAttr(Vt.TokenArray(paths))
    skel.CreateJointNamesAttr(Vt.TokenArray(names))
    skel.CreateBindTransformsAttr(_usd_matrices(bind))
    skel.CreateRestTransformsAttr(_usd_matrices(local_matrices(bind, asset.joint_parents)))

    mesh = UsdGeom.Mesh.Define(stage, MESH)
    points = Vt.Vec3fArray.FromNumpy(arrays["mean_vertices"])
    mesh.CreatePointsAttr(points)
    mesh.CreateFaceVertexCountsAttr(Vt.IntArray.FromNumpy(np.full(len(asset.faces), 3, dtype=np.int32)))
    mesh.CreateFaceVertexIndicesAttr(Vt.IntArray.FromNumpy(arrays["faces"].reshape(-1)))
    mesh.CreateSubdivisionSchemeAttr(UsdGeom.Tokens.none)
    mesh.CreateOrientationAttr(UsdGeom.Tokens.rightHanded)
    lo, hi = arrays["mean_vertices"].min(axis=0), arrays["mean_vertices"].max(axis=0)
    mesh.CreateExtentAttr(Vt.Vec3fArray([Gf.Vec3f(*map(float, lo)), Gf.Vec3f(*map(float, hi))]))
    mp = mesh.GetPrim()
    offsets = (np.sqrt(asset.variances)[:, None, None] * asset.components.astype(np.float64)).astype(np.float32)
    _attr(mp, "userProperties:statbody_name", vt.String, str(meta.get("name")))
    _attr(mp, "userProperties:statbody_asset_version", vt.String, str(meta.get("asset_version")))
    _attr(mp, "userProperties:statbody_format_version", vt.String, str(meta["format_version"]))
    _attr(mp, "userProperties:statbody_units", vt.String, "m")
    for i, pc in enumerate(pcs):
        _attr(mp, f"userProperties:{pc}_eigenvalue_m2", vt.Double, float(asset.variances[i]))
        _attr(mp, f"userProperties:{pc}_max_offset_m", vt.Double, float(np.linalg.norm(offsets[i], axis=1).max()),
              f"largest vertex displacement of shape key {pc} at weight 1 (+1 standard deviation)")
        _attr(mp, f"userProperties:{pc}_explained_variance_ratio", vt.Double, float(asset.explained_variance_ratio[i]))

    binding = UsdSkel.BindingAPI.Apply(mp)
    n = arrays["skin_joint_indices"].shape[1]
    binding.CreateJointIndicesPrimvar(False, n).Set(Vt.IntArray.FromNumpy(arrays["skin_joint_indices"].reshape(-1)))
    binding.CreateJointWeightsPrimvar(False, n).Set(Vt.FloatArray.FromNumpy(arrays["skin_joint_weights"].reshape(-1)))
    binding.CreateGeomBindTransformAttr(Gf.Matrix4d(1.0))
    binding.CreateSkeletonRel().SetTargets([skel.GetPath()])
    binding.CreateBlendShapesAttr(Vt.TokenArray(pcs))
    binding.CreateBlendShapeTargetsRel().SetTargets([Sdf.Path(f"{MESH}/{pc}") for pc in pcs])
    for i, pc in enumerate(pcs):
        shape = UsdSkel.BlendShape.Define(stage, f"{MESH}/{pc}")
        shape.CreateOffsetsAttr(Vt.Vec3fArray.FromNumpy(offsets[i]))
        shape.GetPrim().SetDocumentation(
            f"PCA component {i} at +1 sigma (sqrt(lambda) = {np.sqrt(asset.variances[i]):.6g} m, "
            f"{100 * asset.explained_variance_ratio[i]:.2f}% of the variance)"
        )
    return stage


def _export(stage, path: str | Path, overwrite: bool) -> Path:
    from pxr import Tf

    with atomic_path(path, overwrite) as tmp:
        try:
            ok = stage.GetRootLayer().Export(str(tmp))
        except Tf.ErrorException as exc:  # keep USD's own sentences, not its source locations or our temporary name
            said = [m for m in re.findall(r" : '(.*)'\s*$", _error_text(exc, 4000, keep_lines=True), re.M)
                    if tmp.name not in m]
            raise OSError(f"the USD writer failed: {'; '.join(said) or _error_text(exc)}") from None
        if not ok:
            raise OSError("the USD writer reported a failure")
    return Path(path)


def write_usd(asset: BodyAsset, path: str | Path, overwrite: bool = False) -> Path:
    """Write ``asset`` as a full statbody USD asset, ``.usda`` (text) or ``.usdc``/``.usd`` (binary).

    Written atomically; refuses to replace an existing file unless ``overwrite``.
    """
    _check_suffix(path)
    return _export(build_stage(asset), path, overwrite)


def _check_suffix(path) -> None:
    if Path(path).suffix.lower() not in (".usda", ".usdc", ".usd"):
        raise ValueError(f"cannot write {path} as USD: the name must end in .usda, .usdc or .usd")


def animation_transforms(asset: BodyAsset, translations, poses, shapes, bind_shape) -> np.ndarray:
    """Per-frame local joint transforms (F, J, 4, 4) for a skeleton bound at ``bind_shape``.

    UsdSkel skins the blend-shaped points with ``world_j @ inverse(bind_j)``; the asset skins them about
    the joints of the frame's own shape. Each world transform is therefore moved by
    ``-rot_j (rest_j(shape_f) - rest_j(bind_shape))`` so that UsdSkel (and Blender) reproduce
    ``BodyAsset.evaluate`` exactly; with ``shape_f == bind_shape`` every joint sits at its posed centre.
    """
    rest = asset.joints_of(asset.shaped_vertices(shapes))  # (F, J, 3)
    bind_rest = asset.joints_of(asset.shaped_vertices(bind_shape))
    g = asset.forward_kinematics(rest, poses)  # (F, J, 4, 4) rotation in asset axes, posed centre
    g[..., :3, 3] += translations[:, None, :] - np.einsum("fjxy,fjy->fjx", g[..., :3, :3], rest - bind_rest)
    g[..., :3, :3] = g[..., :3, :3] @ asset.rest_frames
    return local_matrices(g, asset.joint_parents)


def write_usd_animation(asset: BodyAsset, path: str | Path, translations, poses, shapes, fps: float,
                        overwrite: bool = False, bind_shape=None) -> Path:
    """Write the body with a UsdSkel SkelAnimation at ``/Body/Motion`` (frame f = time code f).

    Args:
        translations: (F, 3) metres, as ``evaluate(translation=...)``.
        poses: (F, J, 3) axis-angle per joint in its rest frame, radians.
        shapes: (F, t') shape parameters in sigma; written as the time-sampled blend-shape weights of
            pc00..., which is what the shape keys mean (+1 sigma at weight 1).
        fps: frames per second (timeCodesPerSecond and framesPerSecond).
        bind_shape: (t',) shape of the skeleton's bind pose; default the last frame's shape (the
            converged estimate), so the bones sit on the posed joints.
    The file is also a full asset (``read_usd`` loads it). Posed points equal ``asset.evaluate`` of each
    frame to float32 round-off in UsdSkel and in Blender (whose shape-key slider range, [0, 1] on import,
    must be widened for negative sigma weights; see docs/asset-format.md).
    """
    from pxr import Sdf, UsdSkel, Vt
    from scipy.spatial.transform import Rotation

    _check_suffix(path)
    translations, poses, full = motion_arrays(asset, translations, poses, shapes, fps)
    F = len(poses)
    if bind_shape is None:
        bshape = full[-1]
    else:
        b = np.asarray(bind_shape, dtype=np.float64).reshape(-1)
        if b.size > asset.n_components or not np.isfinite(b).all():
            raise ValueError(f"bind_shape must hold at most {asset.n_components} finite values, got {b.size}")
        bshape = np.pad(b, (0, asset.n_components - b.size))

    stage = build_stage(asset, bind_shape=bshape)
    stage.SetStartTimeCode(0)
    stage.SetEndTimeCode(max(F - 1, 0))
    stage.SetTimeCodesPerSecond(float(fps))
    stage.SetFramesPerSecond(float(fps))
    skel_prim = stage.GetPrimAtPath(SKELETON)
    anim = UsdSkel.Animation.Define(stage, ANIMATION)
    anim.CreateJointsAttr(UsdSkel.Skeleton(skel_prim).GetJointsAttr().Get())
    anim.CreateBlendShapesAttr(Vt.TokenArray(component_names(asset.n_components)))
    local = animation_transforms(asset, translations, poses, full, bshape)
    quats = Rotation.from_matrix(local[..., :3, :3].reshape(-1, 3, 3)).as_quat().reshape(F, -1, 4)  # x, y, z, w
    t_attr, r_attr = anim.CreateTranslationsAttr(), anim.CreateRotationsAttr()
    s_attr, w_attr = anim.CreateScalesAttr(), anim.CreateBlendShapeWeightsAttr()
    s_attr.Set(Vt.Vec3hArray.FromNumpy(np.ones((asset.n_joints, 3), dtype=np.float16)))
    for f in range(F):
        t_attr.Set(Vt.Vec3fArray.FromNumpy(local[f, :, :3, 3].astype(np.float32)), f)
        r_attr.Set(Vt.QuatfArray.FromNumpy(quats[f].astype(np.float32)), f)
        w_attr.Set(Vt.FloatArray.FromNumpy(full[f].astype(np.float32)), f)
    UsdSkel.BindingAPI.Apply(skel_prim).CreateAnimationSourceRel().SetTargets([Sdf.Path(ANIMATION)])
    return _export(stage, path, overwrite)


# ------------------------------------------------------------------ reading
def layer_problems(layer) -> list[str]:
    """Everything in an (unopened-for-composition) layer that would make USD open other files or that
    names external assets: sublayers, references, payloads, inherits, specializes, variant sets,
    value clips, asset-valued attributes."""
    from pxr import Sdf

    problems = [f"sublayer {p!r}" for p in layer.subLayerPaths]
    arcs = {  # prim metadata field -> what it is
        "references": "references", "payload": "payloads", "inheritPaths": "inherits",
        "specializes": "specializes", "variantSetNames": "variant sets", "clips": "value clips",
        "clipSets": "value clips",
    }
    asset_types = (Sdf.ValueTypeNames.Asset, Sdf.ValueTypeNames.AssetArray)

    def visit(path):
        if path.IsPrimPath() or path.IsPrimVariantSelectionPath():
            spec = layer.GetPrimAtPath(path)
            if spec is None:
                return
            found = sorted({arcs[key] for key in spec.ListInfoKeys() if key in arcs})
            problems.extend(f"{what} on <{path}>" for what in found)
        elif path.IsPropertyPath():
            spec = layer.GetPropertyAtPath(path)
            if isinstance(spec, Sdf.AttributeSpec) and spec.typeName in asset_types:
                problems.append(f"asset-path attribute <{path}>")

    layer.Traverse(Sdf.Path.absoluteRootPath, visit)
    return problems


def _error_text(exc: Exception, limit: int = 300, keep_lines: bool = False) -> str:
    """USD's error message, shortened (a corrupt file can put invalid UTF-8 into it)."""
    try:
        text = str(exc)
    except UnicodeDecodeError:
        text = "the parser's message is not valid UTF-8"
    return text[:limit] if keep_lines else " ".join(text.split())[:limit]


def open_untrusted(path: str | Path):
    """Open a USD file as a stage without following anything it points to.

    The layer is parsed on its own (``Sdf.Layer.OpenAsAnonymous``: nothing is composed, and no cached
    copy of an earlier version of the file is reused); if it holds any composition arc or asset path
    the file is refused with AssetError naming them. Otherwise the stage is composed from that layer
    alone.
    """
    from pxr import Sdf, Tf, Usd

    path = Path(path)
    if not path.is_file():
        raise AssetError(path, ["file not found"])
    if path.suffix.lower() not in (".usda", ".usdc", ".usd"):
        raise AssetError(path, [f"not a USD layer file (suffix {path.suffix!r}; expected .usda, .usdc or .usd)"])
    try:
        layer = Sdf.Layer.OpenAsAnonymous(str(path.resolve()))
        if layer is None:
            raise AssetError(path, ["not a readable USD file (corrupt or truncated)"])
        problems = layer_problems(layer)
        if problems:
            shown = "; ".join(problems[:5]) + (f"; and {len(problems) - 5} more" if len(problems) > 5 else "")
            raise AssetError(path, [
                f"refusing a USD file that composes or points to other files (untrusted input): {shown}. "
                "A statbody asset is one self-contained layer; flatten it first (usdcat --flatten) if you trust it"
            ])
        return Usd.Stage.Open(layer, Usd.Stage.LoadNone)
    except Tf.ErrorException as exc:
        raise AssetError(path, [f"not a readable USD file (corrupt or truncated): {_error_text(exc)}"]) from None


def _read(prim, name: str, type_name: str, problems: list[str], dtype=None, shape=None):
    """The authored value of ``prim.name`` checked to have USD type ``type_name`` ('float3[]', ...),
    as a numpy array of ``dtype`` (reshaped to ``shape``) or, without dtype, as USD returns it.
    Appends a specific problem and returns None when it is missing, mistyped or mis-sized."""
    from pxr import Sdf

    attr = prim.GetAttribute(name)
    where = f"<{prim.GetPath()}>.{name}"
    if not attr or not attr.HasAuthoredValue():
        problems.append(f"{where} is missing")
        return None
    expected = Sdf.ValueTypeNames.Find(type_name)
    if attr.GetTypeName().type != expected.type:
        problems.append(f"{where} has type {attr.GetTypeName()}, expected {type_name}")
        return None
    value = attr.Get()
    if value is None:
        problems.append(f"{where} has no value")
        return None
    if dtype is None:
        return value
    a = np.asarray(value, dtype=dtype)
    if shape is not None:
        if a.size != int(np.prod(shape)):
            problems.append(f"{where} has {a.size} values, expected {' x '.join(map(str, shape))} = {int(np.prod(shape))}")
            return None
        a = a.reshape(shape)
    return a


def _find_prims(stage, type_name: str) -> list:
    return [p for p in stage.Traverse() if p.GetTypeName() == type_name]


def _find_parts(stage, path):
    """The SkelRoot, its one Skeleton and its one skinned Mesh; AssetError naming what is missing."""
    from pxr import UsdSkel

    roots = _find_prims(stage, "SkelRoot")
    if not roots:
        raise AssetError(path, ["no SkelRoot prim (a statbody USD asset holds a SkelRoot with a Skeleton and a Mesh)"])
    default = stage.GetDefaultPrim()
    root = default if default and default.GetTypeName() == "SkelRoot" else roots[0]
    skels = [p for p in _find_prims(stage, "Skeleton") if p.GetPath().HasPrefix(root.GetPath())]
    if len(skels) != 1:
        raise AssetError(path, [f"expected one UsdSkel Skeleton under <{root.GetPath()}>, found {len(skels)}"
                                + ("" if skels else " (the skeleton is missing)")])
    meshes = [p for p in _find_prims(stage, "Mesh") if p.GetPath().HasPrefix(root.GetPath()) and p.HasAPI(UsdSkel.BindingAPI)]
    if len(meshes) != 1:
        raise AssetError(path, [f"expected one skinned Mesh (with SkelBindingAPI) under <{root.GetPath()}>, found {len(meshes)}"])
    return root, skels[0], meshes[0]


def _joint_tree(tokens, problems: list[str]) -> tuple[np.ndarray, np.ndarray, dict]:
    """Joint leaf names (J,), parent indices (J,) and path -> index from UsdSkel joint paths."""
    paths = [str(x) for x in tokens]
    index = {p: i for i, p in enumerate(paths)}
    parents = np.full(len(paths), -1, dtype=np.int32)
    for i, p in enumerate(paths):
        if "/" in p:
            parent = p.rsplit("/", 1)[0]
            if index.get(parent, i) >= i:
                problems.append(f"joint {p!r}: parent joint {parent!r} is missing or listed after it")
            else:
                parents[i] = index[parent]
    return np.array([p.rsplit("/", 1)[-1] for p in paths], dtype=np.str_), parents, index


def usd_asset_contents(stage, path) -> tuple[dict[str, np.ndarray], dict, dict]:
    """Raw asset arrays, metadata and the UsdSkel-side values to cross-check (``consistency_problems``)
    from a statbody USD stage; AssetError naming everything missing or malformed."""
    root, skel, mesh = _find_parts(stage, path)
    problems: list[str] = []
    meta_raw = _read(root, NS + "metadata", "string", problems)
    if meta_raw is None:
        raise AssetError(path, problems + ["this is a UsdSkel file but not a statbody asset (no statbody:metadata)"])
    try:
        metadata = json.loads(meta_raw)
    except json.JSONDecodeError as exc:
        raise AssetError(path, [f"statbody:metadata is not valid JSON: {exc}"]) from None
    if not isinstance(metadata, dict):
        raise AssetError(path, ["statbody:metadata JSON must be an object"])

    # skeleton
    joints = _read(skel, "joints", "token[]", problems)
    bind = _read(skel, "bindTransforms", "matrix4d[]", problems, np.float64)
    if problems or not len(joints):
        raise AssetError(path, problems or [f"Skeleton <{skel.GetPath()}> has no joints"])
    J = len(joints)
    names, parents, index = _joint_tree(joints, problems)
    if bind.shape != (J, 4, 4):
        raise AssetError(path, problems + [f"Skeleton bindTransforms hold {len(bind)} matrices for {J} joints"])
    bind = np.swapaxes(bind, -1, -2)  # USD multiplies row vectors; statbody uses column vectors

    # mesh, skin weights and blend shapes
    verts = _read(mesh, "points", "point3f[]", problems, np.float32)
    counts = _read(mesh, "faceVertexCounts", "int[]", problems, np.int64)
    if verts is None or counts is None:
        raise AssetError(path, problems)
    verts, k = verts.reshape(-1, 3), len(verts)
    if (counts != 3).any():
        problems.append(f"Mesh <{mesh.GetPath()}> has {int((counts != 3).sum())} non-triangle face(s); statbody assets are triangle meshes")
    faces = _read(mesh, "faceVertexIndices", "int[]", problems, np.int32, (len(counts), 3))
    skin = {}
    for what, type_name, dtype in (("jointIndices", "int[]", np.int32), ("jointWeights", "float[]", np.float32)):
        attr = mesh.GetAttribute(f"primvars:skel:{what}")
        n = attr.GetMetadata("elementSize") if attr else None
        if attr and (attr.GetMetadata("interpolation") != "vertex" or not isinstance(n, int) or n < 1):
            problems.append(f"primvars:skel:{what} must have vertex interpolation and an elementSize, has "
                            f"{attr.GetMetadata('interpolation')!r} and {n!r}")
            continue
        skin[what] = _read(mesh, f"primvars:skel:{what}", type_name, problems, dtype, (k, n) if n else None)
    if len(skin) == 2 and all(v is not None for v in skin.values()) and skin["jointIndices"].shape != skin["jointWeights"].shape:
        problems.append("primvars:skel:jointIndices and jointWeights have different elementSize")
    mesh_joints = mesh.GetAttribute("skel:joints")
    if mesh_joints and mesh_joints.HasAuthoredValue() and skin.get("jointIndices") is not None:
        # the mesh's own joint order (skel:joints) -> skeleton order
        order = [index.get(str(j), -1) for j in mesh_joints.Get()]
        si = skin["jointIndices"]
        if -1 in order or (si.size and (si.min() < 0 or si.max() >= len(order))):
            problems.append("skel:joints on the mesh names joints the skeleton lacks, or jointIndices exceed it")
        else:
            skin["jointIndices"] = np.asarray(order, dtype=np.int32)[si]
    shapes_attr = mesh.GetAttribute("skel:blendShapes")
    targets_rel = mesh.GetRelationship("skel:blendShapeTargets")
    targets = targets_rel.GetTargets() if targets_rel else []
    if not (shapes_attr and shapes_attr.HasAuthoredValue() and targets):
        raise AssetError(path, problems + [f"Mesh <{mesh.GetPath()}> has no blend shapes (skel:blendShapes / "
                                           "skel:blendShapeTargets); a statbody asset has one per PCA component"])
    shapes = _read(mesh, "skel:blendShapes", "token[]", problems)

    # the statbody data on the SkelRoot
    var = _read(root, NS + "variances", "double[]", problems, np.float64)
    lnames = _read(root, NS + "landmarkNames", "string[]", problems)
    t = len(var) if var is not None else 0
    L = len(lnames) if lnames is not None else 0
    arrays = {
        "mean_vertices": verts,
        "faces": faces,
        "components": _read(root, NS + "components", "float3[]", problems, np.float32, (t, k, 3)),
        "variances": var,
        "explained_variance_ratio": _read(root, NS + "explainedVarianceRatio", "double[]", problems, np.float64),
        "total_variance": _read(root, NS + "totalVariance", "double", problems, np.float64),
        "joint_names": names,
        "joint_parents": parents,
        "joint_orientations": bind[:, :3, :3].astype(np.float32),
        "joint_dof_limits": _read(root, NS + "jointDofLimits", "float[]", problems, np.float32, (J, 3, 2)),
        "regressor_indptr": _read(root, NS + "regressorIndptr", "int[]", problems, np.int32),
        "regressor_indices": _read(root, NS + "regressorIndices", "int[]", problems, np.int32),
        "regressor_weights": _read(root, NS + "regressorWeights", "float[]", problems, np.float32),
        "skin_joint_indices": skin.get("jointIndices"),
        "skin_joint_weights": skin.get("jointWeights"),
        "landmark_names": np.array([str(x) for x in lnames or []], dtype=np.str_),
        "landmark_faces": _read(root, NS + "landmarkFaces", "int[]", problems, np.int32),
        "landmark_barycentrics": _read(root, NS + "landmarkBarycentrics", "float3[]", problems, np.float32, (L, 3)),
    }
    if root.GetAttribute(NS + "landmarkOffsets"):  # optional (format 1.1): absent = zeros
        arrays["landmark_offsets"] = _read(root, NS + "landmarkOffsets", "float3[]", problems, np.float32, (L, 3))
    bind_shape = _read(root, NS + "bindShape", "double[]", problems, np.float64)
    if shapes is not None and len(shapes) != len(targets):
        problems.append(f"skel:blendShapes has {len(shapes)} names but skel:blendShapeTargets {len(targets)} targets")
    elif shapes is not None and len(shapes) != t:
        problems.append(f"the mesh has {len(shapes)} blend shapes but statbody:variances {t} components")
    if problems:
        raise AssetError(path, problems)
    extra = {"blend_shapes": [str(s) for s in shapes], "blend_shape_targets": targets, "bind": bind, "bind_shape": bind_shape}
    return arrays, metadata, extra


def consistency_problems(stage, asset: BodyAsset, extra: dict) -> list[str]:
    """What UsdSkel shows (blend-shape offsets, bind pose) must agree with the statbody data."""
    problems: list[str] = []
    expected = component_names(asset.n_components)
    if extra["blend_shapes"] != expected:
        problems.append(f"blend shapes are named {extra['blend_shapes'][:4]}..., expected {expected[:4]}... in order")
    sigma = np.sqrt(asset.variances)
    for i, target in enumerate(extra["blend_shape_targets"][: asset.n_components]):
        prim = stage.GetPrimAtPath(target)
        if not prim or prim.GetTypeName() != "BlendShape":
            problems.append(f"blend shape target <{target}> is missing or not a BlendShape")
            continue
        off = _read(prim, "offsets", "vector3f[]", problems, np.float32)
        if off is None:
            continue
        if not np.isfinite(off).all():
            problems.append(f"blend shape <{target}> has non-finite offsets")
            continue
        off = off.astype(np.float64).reshape(-1, 3)
        has_indices = prim.GetAttribute("pointIndices").HasAuthoredValue()
        idx = _read(prim, "pointIndices", "int[]", problems, np.int64) if has_indices else np.arange(asset.n_vertices)
        if idx is None or len(idx) != len(off) or (idx.size and (idx.min() < 0 or idx.max() >= asset.n_vertices)):
            problems.append(f"blend shape <{target}> has {len(off)} offsets that do not match its point indices")
            continue
        dense = np.zeros((asset.n_vertices, 3))
        dense[idx] = off
        err = np.abs(dense - sigma[i] * asset.components[i]).max()
        if err > OFFSET_TOL + 1e-6 * sigma[i]:
            problems.append(f"blend shape {expected[i]} offsets differ from sqrt(lambda) e by up to {err:.3g} m "
                            "(edited in a DCC tool? the statbody data and the shape keys disagree)")
    bshape = extra["bind_shape"]
    if bshape.size > asset.n_components:
        problems.append(f"statbody:bindShape has {bshape.size} values for {asset.n_components} components")
    else:
        joints = asset.joints_of(asset.shaped_vertices(bshape)) if bshape.size else asset.joints_of(asset.mean_vertices)
        err = np.abs(extra["bind"][:, :3, 3] - joints).max()
        if err > BIND_TOL:
            problems.append(f"Skeleton bindTransforms are up to {err:.3g} m from the regressed joints of the bind shape")
    return problems


def read_usd(path: str | Path) -> BodyAsset:
    """Load a statbody USD asset (``write_usd`` / ``write_usd_animation`` output) and validate it fully.

    Raises AssetError naming the file and each problem: unreadable file, composition arcs or asset
    paths (never followed), missing skeleton / skinned mesh / blend shapes / statbody data, any
    ``asset_problems`` (including the content checksum), or blend shapes and bind pose that disagree
    with the stored model.
    """
    from pxr import Tf

    stage = open_untrusted(path)
    try:  # a .usdc reads values lazily: corrupt data surfaces here
        arrays, metadata, extra = usd_asset_contents(stage, path)
        problems = asset_problems(arrays, metadata)
        if problems:
            raise AssetError(path, problems)
        asset = asset_from_arrays(arrays, metadata)
        problems = consistency_problems(stage, asset, extra)
    except Tf.ErrorException as exc:
        raise AssetError(path, [f"corrupt USD data: {_error_text(exc)}"]) from None
    if problems:
        raise AssetError(path, problems)
    return asset


def usd_validation_report(path: str | Path) -> dict:
    """USD's own validation of the file: ``{"errors", "warnings", "validators", "unloadable"}``.

    Runs every registered ``pxr.UsdValidation`` validator (``validators``: how many ran; ``unloadable``:
    names whose plugin library is missing, as in the broken usd-core 25.5 wheel) and, where the installed
    usd-core still has it, ``UsdUtils.ComplianceChecker``. The file is opened with ``open_untrusted``
    first (AssetError if it composes other files).
    """
    from pxr import Tf, UsdUtils

    stage = open_untrusted(path)
    report = {"errors": [], "warnings": [], "validators": 0, "unloadable": []}
    try:
        from pxr import UsdValidation
    except ImportError:  # usd-core before 25.2
        UsdValidation = None
    if UsdValidation is not None:
        registry = UsdValidation.ValidationRegistry()
        validators = []
        for meta in registry.GetAllValidatorMetadata():
            try:
                validators.append(registry.GetOrLoadValidatorByName(meta.name))
            except Tf.ErrorException:
                report["unloadable"].append(str(meta.name))
        report["validators"] = len(validators)
        kinds = UsdValidation.ValidationErrorType
        for err in UsdValidation.ValidationContext(validators).Validate(stage):
            if err.GetType() == kinds.Error:
                report["errors"].append(err.GetErrorAsString())
            elif err.GetType() == kinds.Warn:
                report["warnings"].append(err.GetErrorAsString())
    if hasattr(UsdUtils, "ComplianceChecker"):
        checker = UsdUtils.ComplianceChecker()
        checker.CheckCompliance(str(path))
        report["errors"] += [str(e) for e in checker.GetErrors()] + [f"failed check: {c}" for c in checker.GetFailedChecks()]
        report["warnings"] += [str(w) for w in checker.GetWarnings()]
    return report


def usd_validation_errors(path: str | Path) -> list[str]:
    """The errors of ``usd_validation_report`` (empty list = valid)."""
    return usd_validation_report(path)["errors"]


def usd_validation_warnings(path: str | Path) -> list[str]:
    """The warnings of ``usd_validation_report``."""
    return usd_validation_report(path)["warnings"]

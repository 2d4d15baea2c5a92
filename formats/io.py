"""Load and save a body asset by file type; the shipped default asset."""

from __future__ import annotations

from importlib import resources
from pathlib import Path

from .asset import BodyAsset
from .validate import AssetError

NPZ_SUFFIXES = (".npz",)
USD_SUFFIXES = (".usd", ".usda", ".usdc")
GLTF_SUFFIXES = (".glb",)


def default_asset_path() -> Path:
    """Path of the body asset shipped inside the package (``formats/data/default_body.npz``)."""
    return Path(str(resources.files("formats").joinpath("data/default_body.npz")))


def resolve_asset_path(path: str | Path | None) -> Path:
    """``None`` or ``'default'`` -> the shipped asset; anything else -> that path."""
    if path is None or str(path) == "default":
        return default_asset_path()
    return Path(path)


def load_asset(path: str | Path | None = "default") -> BodyAsset:
    """Load and validate an asset from ``.npz`` or ``.usd/.usda/.usdc`` ('default' = the shipped one)."""
    path = resolve_asset_path(path)
    suffix = path.suffix.lower()
    if suffix in NPZ_SUFFIXES:
        from .npz import read_npz

        return read_npz(path)
    if suffix in USD_SUFFIXES:
        from .usd import read_usd

        return read_usd(path)
    raise AssetError(path, [f"unknown asset file type {suffix!r}; expected one of {', '.join(NPZ_SUFFIXES + USD_SUFFIXES)}"])


def save_asset(asset: BodyAsset, path: str | Path, overwrite: bool = False) -> Path:
    """Write ``asset`` atomically as ``.npz``, ``.usda/.usdc/.usd`` or ``.glb`` (chosen by suffix)."""
    path = Path(path)
    suffix = path.suffix.lower()
    if suffix in NPZ_SUFFIXES:
        from .npz import write_npz

        return write_npz(asset, path, overwrite)
    if suffix in USD_SUFFIXES:
        from .usd import write_usd

        return write_usd(asset, path, overwrite)
    if suffix in GLTF_SUFFIXES:
        from .gltf import write_gltf

        return write_gltf(asset, path, overwrite)
    raise ValueError(f"cannot write {path}: unknown suffix {suffix!r}; use .npz, .usda, .usdc or .glb")


EXPORT_SUFFIXES = {"usd": ".usda", "usda": ".usda", "usdc": ".usdc", "gltf": ".glb", "npz": ".npz"}


def export_asset(asset: BodyAsset, fmt: str, out: str | Path | None = None, overwrite: bool = False) -> Path:
    """Write ``asset`` in format ``fmt`` (usd|usda|usdc|gltf|npz) to ``out`` (default ``<name>.<suffix>``)."""
    if fmt not in EXPORT_SUFFIXES:
        raise ValueError(f"unknown export format {fmt!r}; expected one of {', '.join(EXPORT_SUFFIXES)}")
    suffix = EXPORT_SUFFIXES[fmt]
    path = Path(out) if out else Path(f"{asset.metadata.get('name', 'body')}{suffix}")
    if path.suffix.lower() != suffix and not (fmt == "usd" and path.suffix.lower() in USD_SUFFIXES):
        raise ValueError(f"output {path} does not end in {suffix} as format {fmt!r} needs")
    return save_asset(asset, path, overwrite)

"""statbody asset formats: the ``BodyAsset`` model and its npz / USD / glTF / BVH readers and writers.

Coordinates are metres, right-handed, +Z up, subject facing -Y (see ``docs/asset-format.md``).
This package depends on nothing else in statbody.
"""

from .asset import FORMAT_VERSION, SCHEMA, BodyAsset, rodrigues
from .atomic import OutputError
from .io import default_asset_path, load_asset, resolve_asset_path, save_asset
from .validate import AssetError

__all__ = [
    "AssetError",
    "BodyAsset",
    "FORMAT_VERSION",
    "OutputError",
    "SCHEMA",
    "default_asset_path",
    "load_asset",
    "resolve_asset_path",
    "rodrigues",
    "save_asset",
]

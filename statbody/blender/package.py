"""Write the statbody Blender add-on as an installable extension zip (Blender 4.2+ ``blender_manifest.toml``).

The zip holds ``addon/`` at its root (manifest version = the statbody version) and, in ``vendor/formats/``,
the statbody ``formats`` modules the add-on reads assets and tracks with (npz/USD readers, validation,
``BodyAsset``; numpy-only where scipy is absent, as in Blender) and the default body. Members are sorted
with a fixed timestamp, so the same statbody gives the same zip.
"""

from __future__ import annotations

import re
import zipfile
from pathlib import Path

import formats
from formats.atomic import atomic_path

from .. import __version__

ADDON_DIR = Path(__file__).with_name("addon")
FORMATS_DIR = Path(formats.__file__).parent
# formats modules the add-on imports (directly or through formats/__init__.py and io.py); the others
# (gltf, bvh, summary) need pygltflib/scipy, which Blender does not have
VENDORED = ("__init__.py", "asset.py", "atomic.py", "io.py", "measure.py", "mesh.py", "motion.py", "npz.py", "sections.py", "usd.py",
            "validate.py", "data/default_body.npz")
ZIP_EPOCH = (1980, 1, 1, 0, 0, 0)


def addon_members() -> dict[str, bytes]:
    """Archive name -> bytes of every file of the add-on zip."""
    members = {}
    for path in sorted(ADDON_DIR.rglob("*")):
        if path.is_file() and "__pycache__" not in path.parts and path.suffix in (".py", ".toml"):
            members[path.relative_to(ADDON_DIR).as_posix()] = path.read_bytes()
    manifest = members["blender_manifest.toml"].decode()
    manifest, n = re.subn(r'(?m)^version = "[^"]*"$', f'version = "{__version__}"', manifest)
    if n != 1:
        raise RuntimeError("blender_manifest.toml has no single 'version = ...' line")
    members["blender_manifest.toml"] = manifest.encode()
    members["vendor/__init__.py"] = b'"""Bundled copies of statbody packages (written by statbody.blender.package)."""\n'
    for name in VENDORED:
        members[f"vendor/formats/{name}"] = (FORMATS_DIR / name).read_bytes()
    return members


def write_addon_zip(out: str | Path, overwrite: bool = False) -> Path:
    """Write the add-on zip to ``out`` atomically (refusing to replace a file unless ``overwrite``)."""
    with atomic_path(out, overwrite) as tmp:
        with zipfile.ZipFile(tmp, "w", compression=zipfile.ZIP_DEFLATED) as zf:
            for name, data in sorted(addon_members().items()):
                info = zipfile.ZipInfo(name, date_time=ZIP_EPOCH)
                info.compress_type = zipfile.ZIP_DEFLATED
                info.external_attr = 0o644 << 16
                zf.writestr(info, data)
    return Path(out)

"""statbody: 3D body scans to a statistical, riggable body model, and multi-camera shape + motion capture.

The application layer: the ``statbody`` command line (``statbody.cli``), the local/Dask job runner
(``statbody.jobs``) and the end-to-end demo. The work itself lives in the packages ``shapemodel``
(registration, model, rig), ``formats`` (the asset and its file formats) and ``tracking``.
"""

from importlib import metadata as _metadata

try:
    __version__ = _metadata.version("statbody")
except _metadata.PackageNotFoundError:  # running from a source tree without installing
    __version__ = "0.0.0+unknown"

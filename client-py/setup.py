"""Build hook: generate the gRPC stubs (lmap_client/proto/, git-ignored) from ../proto before packaging.

Everything else is in pyproject.toml. ``lmap_client._protogen`` is loaded by path because the rest of the
package cannot be imported inside the isolated build environment (it has grpcio-tools, not gymnasium).
Editable installs also regenerate on import whenever the .proto changes (see lmap_client/_protogen.py).
"""

import importlib.util
from pathlib import Path

from setuptools import setup

_spec = importlib.util.spec_from_file_location("_lmap_protogen", Path(__file__).resolve().parent / "lmap_client" / "_protogen.py")
_protogen = importlib.util.module_from_spec(_spec)
_spec.loader.exec_module(_protogen)
_protogen.ensure()

setup()

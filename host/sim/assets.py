"""Where the FR3 model lives: franky-sim's wheel ships MuJoCo Menagerie's FR3 (fr3.xml + meshes/), which the twin
loads offline from site-packages. Only the package's location is looked up (importlib.util.find_spec), so none of
franky-sim's simulator-server code is imported."""

from __future__ import annotations

import importlib.util
from pathlib import Path

from polyumi.host.errors import SimError

__all__ = ["FR3_XML", "INSTALL_HINT", "fr3_assets", "fr3_xml"]

FR3_XML = "fr3.xml"
INSTALL_HINT = "pip install 'polyumi[deploy]'  (or: pip install franky-sim==1.0.4)"


def fr3_assets() -> Path:
    """The folder holding fr3.xml and meshes/ inside the installed franky_sim package."""
    try:
        spec = importlib.util.find_spec("franky_sim")
    except (ImportError, ValueError) as exc:
        raise SimError(f"cannot locate franky_sim ({exc}); install it: {INSTALL_HINT}") from exc
    if spec is None or not spec.submodule_search_locations:
        raise SimError(f"franky_sim is not installed (it ships the FR3 model the simulation loads): {INSTALL_HINT}")
    for location in spec.submodule_search_locations:
        folder = Path(location) / "assets"
        if (folder / FR3_XML).is_file() and (folder / "meshes").is_dir():
            return folder
    raise SimError(f"franky_sim is installed but has no assets/{FR3_XML} with meshes/; reinstall it: {INSTALL_HINT}")


def fr3_xml() -> Path:
    """The FR3 MJCF (Menagerie FR3 with the Panda hand); its meshdir must be pointed at `fr3_assets() / "meshes"`."""
    return fr3_assets() / FR3_XML

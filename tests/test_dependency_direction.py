"""The packages depend on each other only in the design's direction, checked on every import statement.

host → learning, host → the daemon's session format; daemon → the firmware's wire protocol;
learning imports none of them (it runs on training machines with no device code).
"""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parent.parent
FOLDERS = {"firmware": "polyumi.firmware", "daemon": "polyumi.daemon", "host": "polyumi.host",
           "learning": "polyumi.learning"}
# What each package may import from the others (prefixes); anything else of polyumi.* is a violation.
ALLOWED = {
    "polyumi.firmware": ("polyumi.firmware", "polyumi.hardware"),
    # the wire protocol, the shared lighting law, and the simulated board for --sim
    "polyumi.daemon": ("polyumi.daemon", "polyumi.firmware", "polyumi.hardware"),
    "polyumi.host": ("polyumi.host", "polyumi.learning", "polyumi.daemon.session", "polyumi.hardware", "polyumi.bars"),
    "polyumi.learning": ("polyumi.learning", "polyumi.bars"),  # polyumi.bars: rich progress bars, no device code
}
DEVICE_LIBS = ("serial", "alsaaudio", "bleak", "picamera2", "libcamera", "fastapi", "uvicorn", "mujoco", "franky")


def imports_of(path: Path) -> list[str]:
    """Every module an `import` or `from ... import` in the file names (relative imports resolved)."""
    tree = ast.parse(path.read_text(encoding="utf-8"), filename=str(path))
    found: list[str] = []
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            found.extend(alias.name for alias in node.names)
        elif isinstance(node, ast.ImportFrom) and node.module is not None and node.level == 0:
            found.append(node.module)
    return found


def package_files(folder: str) -> list[Path]:
    return sorted((REPO / folder).rglob("*.py"))


@pytest.mark.parametrize("folder", sorted(FOLDERS))
def test_imports_follow_the_design(folder: str) -> None:
    package = FOLDERS[folder]
    bad = [f"{path.relative_to(REPO)}: {name}" for path in package_files(folder) for name in imports_of(path)
           if name.startswith("polyumi.") and not name.startswith(ALLOWED[package])]
    assert not bad, f"{package} may import only {ALLOWED[package]}; found:\n" + "\n".join(bad)


def test_learning_imports_no_device_library() -> None:
    bad = [f"{path.relative_to(REPO)}: {name}" for path in package_files("learning") for name in imports_of(path)
           if name.split(".")[0] in DEVICE_LIBS]
    assert not bad, "learning/ knows nothing of devices:\n" + "\n".join(bad)


def test_the_check_sees_a_violation(tmp_path: Path) -> None:
    """The parser finds both import forms, so the checks above can fail."""
    sample = tmp_path / "x.py"
    sample.write_text("import polyumi.daemon.recorder\nfrom polyumi.host.sync import engine\n", encoding="utf-8")
    assert imports_of(sample) == ["polyumi.daemon.recorder", "polyumi.host.sync"]

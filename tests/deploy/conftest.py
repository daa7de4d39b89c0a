"""Shared fixtures for the deployment tests: headless MuJoCo (EGL) and one scene per module."""

from __future__ import annotations

import os

os.environ.setdefault("MUJOCO_GL", "egl")  # before anything imports mujoco: the tests render offscreen

from collections.abc import Iterator
from typing import TYPE_CHECKING

import pytest

if TYPE_CHECKING:
    from polyumi.host.sim.scene import Scene


@pytest.fixture(scope="module")
def scene() -> Iterator[Scene]:
    """The bare scene (FR3 + PolyUMI end effector + table), built once per module; reset it before use."""
    pytest.importorskip("mujoco", reason="the simulation needs mujoco: pip install 'polyumi[deploy]'")
    from polyumi.host.sim.scene import build_scene

    built = build_scene()
    yield built
    built.reset()

"""The MuJoCo twin of the FR3 with the PolyUMI end effector (docs/sim.md).

    assets   where franky-sim's FR3 model lives (loaded offline from site-packages)
    scene    build_scene(): the FR3, the end effector (fingers, tactile pad, cameras, tcp site), the table, fixtures
    render   the wrist and tactile camera renderers (the tactile view shows contact imprints)
    audio    the contact-microphone synthesizer (impacts, friction noise) fed by every physics step
    sensors  SimSensors: the types.Sensors of the twin
    robot    SimArm: the 1 kHz impedance-controlled arm (types.Arm)
    tasks    simulated tasks and their fixtures; experts: their scripted policies

Nothing is imported here, so `polyumi deploy --robot fr3` does not need MuJoCo. Rendering is headless: MUJOCO_GL
defaults to "egl" (set before the first `import mujoco`; an explicit MUJOCO_GL wins).
"""

from __future__ import annotations

import os

os.environ.setdefault("MUJOCO_GL", "egl")

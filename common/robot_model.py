"""The iiwa 14 model, one MJCF for MuJoCo (the simulator) and Pinocchio (the controller).

The tool is configured through MjSpec before compiling, so both libraries see the same TCP and mass.
"""

from __future__ import annotations

import tempfile
from dataclasses import dataclass
from pathlib import Path

import mujoco
import numpy as np

from common.config import ToolConfig

# The manufacturer's limits live in their own module (the config uses them too); importable from here as well.
from common.robot_limits import POSITION_LIMIT_RAD, TORQUE_LIMIT_NM, VELOCITY_LIMIT_RAD_S  # noqa: F401

MODEL_DIR = Path(__file__).resolve().parent / "models" / "iiwa14"
ROBOT_XML = MODEL_DIR / "iiwa14.xml"
SCENE_XML = MODEL_DIR / "scene.xml"
BLOCK_SCENE_XML = MODEL_DIR / "scene_block.xml"
PEG_TOOL_XML = MODEL_DIR / "peg_tool.xml"
#: Peg-in-hole scenes: a box with a hole (two contact frictions) and the peg of ``peg_tool.xml`` on the tool.
PEG_SCENES = {"peg": MODEL_DIR / "scene_peg.xml", "peg_rough": MODEL_DIR / "scene_peg_rough.xml"}

JOINT_NAMES = tuple(f"joint{i}" for i in range(1, 8))
LINK_NAMES = tuple(f"link{i}" for i in range(1, 8))
TCP_SITE = "tcp"
FLANGE_SITE = "flange"
TOOL_BODY = "tool"

LINK_MASSES_KG = {"base": 5.0, "link1": 5.76, "link2": 6.35, "link3": 3.5, "link4": 3.5,
                  "link5": 3.5, "link6": 1.8, "link7": 1.2}


class ModelError(RuntimeError):
    """The model file is missing or does not compile."""


@dataclass(frozen=True)
class SimOptions:
    """Simulator-only options: they change the plant, never the controller's model."""

    scene: str = "table"
    timestep_s: float = 0.001
    joint_damping_nm_s_rad: float = 0.0
    joint_frictionloss_nm: float = 0.0
    gravity_compensation: bool = False
    """The robot's own gravity compensation, as MuJoCo's: g(q) of the arm and everything it carries (``gravcomp``),
    added to the joints' actuator torque (``actgravcomp``), where the sum is clamped at the torque limits."""


def _spec(path: Path, tool: ToolConfig) -> mujoco.MjSpec:
    if not path.is_file():
        raise ModelError(f"robot model not found: {path}")
    try:
        spec = mujoco.MjSpec.from_file(str(path))
    except Exception as exc:  # MuJoCo raises ValueError with the parser's message
        raise ModelError(f"cannot parse {path}: {exc}") from None
    body = spec.body(TOOL_BODY)
    site = spec.site(TCP_SITE)
    if body is None or site is None:
        raise ModelError(f"{path} has no '{TOOL_BODY}' body or '{TCP_SITE}' site")
    site.pos = list(tool.tcp_offset_m)
    site.quat = list(tool.tcp_quat_wxyz)
    body.mass = float(tool.mass_kg)
    body.ipos = list(tool.com_m)
    # A point-like tool: a small inertia that scales with its mass keeps the model well posed.
    i = max(tool.mass_kg, 1e-6) * 1e-3
    body.inertia = [i, i, i]
    return spec


def load_mujoco(tool: ToolConfig | None = None, options: SimOptions | None = None) -> mujoco.MjModel:
    """Compile the simulated plant: the scene (or the robot alone) with the configured tool."""
    tool = tool or ToolConfig()
    options = options or SimOptions()
    path = {"table": SCENE_XML, "block": BLOCK_SCENE_XML, **PEG_SCENES}.get(options.scene, ROBOT_XML)
    spec = _spec(path, tool)
    if options.scene in PEG_SCENES:  # the peg tool: attached to the tool body, in the simulated plant only
        peg = mujoco.MjSpec.from_file(str(PEG_TOOL_XML))
        spec.body(TOOL_BODY).add_frame().attach_body(peg.body("body"), "peg_", "")
    for name, limit_nm in zip(JOINT_NAMES, TORQUE_LIMIT_NM, strict=True):
        joint = spec.joint(name)
        joint.damping = [options.joint_damping_nm_s_rad, 0.0, 0.0]  # MuJoCo 4: polynomial coefficients
        joint.frictionloss = options.joint_frictionloss_nm
        # The joint's total actuator torque (the motor's plus any gravity compensation) within the drive's limit.
        joint.actgravcomp = True
        joint.actfrclimited = mujoco.mjtLimited.mjLIMITED_TRUE
        joint.actfrcrange = [-float(limit_nm), float(limit_nm)]
    if options.gravity_compensation:
        for body in [spec.body(LINK_NAMES[0]), *spec.body(LINK_NAMES[0]).find_all(mujoco.mjtObj.mjOBJ_BODY)]:
            body.gravcomp = 1.0
    spec.option.timestep = options.timestep_s
    try:
        return spec.compile()
    except Exception as exc:
        raise ModelError(f"cannot compile {path}: {exc}") from None


def robot_xml(tool: ToolConfig | None = None) -> str:
    """The robot-only MJCF with the configured tool, as text (what Pinocchio loads)."""
    return _spec(ROBOT_XML, tool or ToolConfig()).to_xml()


def load_pinocchio(tool: ToolConfig | None = None):  # -> pinocchio.Model
    """Build the controller's Pinocchio model from the same MJCF and tool as the simulator."""
    import pinocchio as pin  # imported here: the simulator side does not need it

    xml = robot_xml(tool)
    with tempfile.TemporaryDirectory() as tmp:
        path = Path(tmp) / "iiwa14.xml"
        path.write_text(xml, encoding="utf-8")
        return pin.buildModelFromMJCF(str(path))


def joint_ids(model: mujoco.MjModel) -> np.ndarray:
    """qpos/qvel indices of the seven arm joints, in order."""
    return np.array([model.joint(name).qposadr[0] for name in JOINT_NAMES])



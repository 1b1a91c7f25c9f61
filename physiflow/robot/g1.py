"""The Unitree G1 (29 DoF): physiflow's own MJCF, loaders for official MJCFs, PD servo gains.

The built-in model (``assets/g1_29dof.xml``) has Unitree's body tree, joint names and order, axes,
ranges, link frames, masses, inertias, armature, friction and torque limits, with primitive collision
shapes. Its 29 actuators are torque motors; :func:`attach_pd_servos` turns them into joint-position
PD servos evaluated inside ``mj_step`` (so a 1 kHz PD loop costs no Python per physics step).
"""

from __future__ import annotations

import functools
from collections.abc import Mapping
from dataclasses import dataclass
from importlib import resources
from pathlib import Path
from types import MappingProxyType

import mujoco
import numpy as np

_LEG = ("hip_pitch", "hip_roll", "hip_yaw", "knee", "ankle_pitch", "ankle_roll")
_ARM = ("shoulder_pitch", "shoulder_roll", "shoulder_yaw", "elbow", "wrist_roll", "wrist_pitch", "wrist_yaw")


def _sided(parts: tuple[str, ...], suffix: str) -> tuple[str, ...]:
    return tuple(f"{side}_{part}_{suffix}" for side in ("left", "right") for part in parts)


G1_JOINT_NAMES: tuple[str, ...] = (
    _sided(_LEG, "joint") + ("waist_yaw_joint", "waist_roll_joint", "waist_pitch_joint") + _sided(_ARM, "joint")
)
"""The 29 actuated joints in MuJoCo order (legs, waist, arms), the order of every joint vector."""

G1_BODY_NAMES: tuple[str, ...] = (
    ("pelvis",) + _sided(_LEG, "link") + ("waist_yaw_link", "waist_roll_link", "torso_link") + _sided(_ARM, "link")
)
"""The 30 bodies of the robot in MuJoCo order (the world body excluded)."""

G1_SITE_NAMES: tuple[str, ...] = ("imu", "torso_imu", "head", "left_foot", "right_foot", "left_hand", "right_hand")
EGO_CAMERA = "ego"
"""Head camera (Unitree's D435 mount on the torso link, pitched down 47.6 degrees)."""
TRACK_CAMERA = "track"
"""Third-person camera that follows the robot's centre of mass."""
STAND_KEYFRAME = "stand"
ROOT_JOINT = "floating_base_joint"


def _gain_rule(joint: str) -> tuple[float, float]:
    """Default (stiffness Nm/rad, damping Nms/rad) of one joint; see :data:`DEFAULT_PD_GAINS`."""
    rules = (
        ("ankle_pitch", 200.0), ("ankle_roll", 40.0), ("knee", 200.0), ("hip", 150.0), ("waist_yaw", 150.0),
        ("waist", 100.0), ("wrist_pitch", 20.0), ("wrist_yaw", 20.0), ("", 40.0),
    )  # fmt: skip
    kp = next(kp for key, kp in rules if key in joint)
    return kp, kp / 20.0


DEFAULT_PD_GAINS: Mapping[str, tuple[float, float]] = MappingProxyType({j: _gain_rule(j) for j in G1_JOINT_NAMES})
"""Joint name -> (kp, kd) of the default PD servos: hips and waist yaw 150, knees 200, ankle pitch 200,
ankle roll 40, waist roll/pitch 100, shoulders, elbows and wrist roll 40, wrist pitch/yaw 20; kd = kp / 20.
Ankle pitch is stiff enough (200) for the robot to stand passively in the ``stand`` keyframe; with
Unitree's deployment value of 40 it falls within two seconds and only a policy can balance it."""


def _mirror_partner(joint: str) -> str:
    return joint.replace("left_", "@").replace("right_", "left_").replace("@", "right_")


MIRROR_JOINT_INDEX: np.ndarray = np.array([G1_JOINT_NAMES.index(_mirror_partner(j)) for j in G1_JOINT_NAMES])
"""For each joint, its left-right counterpart's index (the waist joints are their own)."""
MIRROR_JOINT_SIGN: np.ndarray = np.array([1.0 if j.endswith("pitch_joint") or j.endswith("knee_joint")
                                          or j.endswith("elbow_joint") else -1.0 for j in G1_JOINT_NAMES])
"""The sign a joint angle takes in the mirror image (through the robot's sagittal x-z plane): pitch axes (y)
keep it, roll (x) and yaw (z) axes flip it."""


def mirror_joint_positions(joints: np.ndarray) -> np.ndarray:
    """Joint angles ``[..., 29]`` of the robot's mirror image through its sagittal plane (left and right swapped,
    roll and yaw negated). Mirroring twice gives the angles back."""
    return np.asarray(joints)[..., MIRROR_JOINT_INDEX] * MIRROR_JOINT_SIGN


# Reflected rotor inertia (kg m^2) of the G1's motor types, as BeyondMimic and mjlab model them (motor rotor
# inertia x gear ratio^2); the ankles and waist roll/pitch are driven by two 5020 motors through linkages.
MOTOR_ARMATURE: Mapping[str, float] = MappingProxyType(
    {"5020": 0.003609725, "7520_14": 0.010177520, "7520_22": 0.025101925, "4010": 0.00425})


def _motor(joint: str) -> tuple[str, float]:
    """(motor type, how many of it) driving one joint."""
    rules = (("hip_roll", "7520_22", 1), ("knee", "7520_22", 1), ("hip", "7520_14", 1), ("waist_yaw", "7520_14", 1),
             ("ankle", "5020", 2), ("waist", "5020", 2), ("wrist_pitch", "4010", 1), ("wrist_yaw", "4010", 1),
             ("", "5020", 1))  # fmt: skip
    return next((motor, count) for key, motor, count in rules if key in joint)


def motor_armature(joint: str) -> float:
    """The reflected motor inertia (kg m^2) of one joint (:data:`MOTOR_ARMATURE`)."""
    motor, count = _motor(joint)
    return count * MOTOR_ARMATURE[motor]


def armature_pd_gains(*, frequency_hz: float = 10.0, damping_ratio: float = 2.0) -> Mapping[str, tuple[float, float]]:
    """Joint name -> (kp, kd) of a second-order servo on each joint's motor armature ``a``:
    ``kp = a * w^2``, ``kd = 2 * damping_ratio * a * w`` with ``w = 2 pi frequency_hz`` (BeyondMimic's and
    mjlab's G1 gains at the defaults: 10 Hz, damping ratio 2)."""
    w = 2.0 * np.pi * frequency_hz
    return MappingProxyType({j: (motor_armature(j) * w * w, 2.0 * damping_ratio * motor_armature(j) * w)
                             for j in G1_JOINT_NAMES})


@dataclass(frozen=True)
class ServoScheme:
    """The PD servos of a G1 model: ``gains`` (joint -> (kp, kd)) and, where set, the joint ``armature`` that the
    scheme writes into the model (joint -> kg m^2; ``None`` keeps the file's)."""

    gains: Mapping[str, tuple[float, float]]
    armature: Mapping[str, float] | None = None


SERVO_SCHEMES: Mapping[str, ServoScheme] = MappingProxyType({
    "stiff": ServoScheme(DEFAULT_PD_GAINS),
    "armature": ServoScheme(armature_pd_gains(), MappingProxyType({j: motor_armature(j) for j in G1_JOINT_NAMES})),
})  # fmt: skip
"""The PD servo schemes by name: ``"stiff"`` (:data:`DEFAULT_PD_GAINS`, the model's armature; the robot stands
passively) and ``"armature"`` (:func:`armature_pd_gains` on the motors' reflected inertia, which the model then
carries as its joint armature: the peers' gains; only a policy keeps the robot up)."""


def servo_scheme(name: str) -> ServoScheme:
    """The :data:`SERVO_SCHEMES` entry ``name``; an unknown name raises a ``ValueError`` listing the known ones."""
    if name not in SERVO_SCHEMES:
        raise ValueError(f"unknown PD gain scheme {name!r}; known: {sorted(SERVO_SCHEMES)}")
    return SERVO_SCHEMES[name]


def builtin_model_path() -> Path:
    """Path of the built-in MJCF inside the installed package."""
    return Path(str(resources.files("physiflow.robot") / "assets" / "g1_29dof.xml"))


def check_g1_joints(joint_names: list[str] | tuple[str, ...], *, source: str) -> None:
    """Raise ``ValueError`` unless the hinge joints are exactly :data:`G1_JOINT_NAMES`, in order.

    ``source`` (a file name) is named in the error, together with every missing or extra joint.
    """
    names = list(joint_names)
    missing = [j for j in G1_JOINT_NAMES if j not in names]
    extra = [j for j in names if j not in G1_JOINT_NAMES]
    if missing or extra:
        raise ValueError(f"{source}: not a G1 29-DoF model; missing joints {missing}, extra joints {extra}")
    if tuple(names) != G1_JOINT_NAMES:
        raise ValueError(f"{source}: G1 joints are out of MuJoCo order; got {names}, expected {list(G1_JOINT_NAMES)}")


def g1_spec(path: str | Path | None = None) -> mujoco.MjSpec:
    """An editable :class:`mujoco.MjSpec` of the G1, to attach props, cameras or a floor before compiling.

    Args:
        path: ``None`` for physiflow's built-in model, or the path of an official G1 MJCF (Unitree's
            ``g1_29dof.xml``, MuJoCo Menagerie's ``unitree_g1/g1.xml``), checked to hold the same
            29 joints in the same order.
    """
    file = builtin_model_path() if path is None else Path(path)
    if not file.is_file():
        raise FileNotFoundError(f"G1 model file not found: {file}")
    spec = mujoco.MjSpec.from_file(str(file))
    hinges = [j.name for j in spec.joints if j.type != mujoco.mjtJoint.mjJNT_FREE]
    check_g1_joints(hinges, source=str(file))
    return spec


def load_g1_model(path: str | Path | None = None) -> mujoco.MjModel:
    """Compile the G1 (``None``: the built-in model; else an official MJCF, see :func:`g1_spec`)."""
    return g1_spec(path).compile()


def g1_mjcf(path: str | Path | None = None):
    """The G1 as a dm_control ``mjcf.RootElement`` (for composing arenas the dm_control way)."""
    from dm_control import mjcf

    g1_spec(path)  # validates the joints with a clear error before dm_control parses it
    return mjcf.from_path(str(builtin_model_path() if path is None else path))


@functools.cache
def torque_limits() -> np.ndarray:
    """Per-joint torque limits ``[29]`` (Nm) of the built-in model, in :data:`G1_JOINT_NAMES` order."""
    return _builtin_torque_limits().copy()


@functools.cache
def _builtin_torque_limits() -> np.ndarray:
    model = load_g1_model()
    return np.array([model.jnt_actfrcrange[model.joint(j).id, 1] for j in G1_JOINT_NAMES])


def pd_gain_arrays(gains: Mapping[str, tuple[float, float]] = DEFAULT_PD_GAINS) -> tuple[np.ndarray, np.ndarray]:
    """``(kp [29], kd [29])`` in joint order from a joint -> (kp, kd) mapping covering all 29 joints."""
    missing = [j for j in G1_JOINT_NAMES if j not in gains]
    if missing:
        raise ValueError(f"PD gains missing for joints {missing}")
    kp, kd = zip(*(gains[j] for j in G1_JOINT_NAMES), strict=True)
    return np.asarray(kp, dtype=float), np.asarray(kd, dtype=float)


def attach_pd_servos(spec: mujoco.MjSpec, gains: Mapping[str, tuple[float, float]] | str = DEFAULT_PD_GAINS) -> None:
    """Replace the G1's actuators by joint-position PD servos, one per joint in joint order (in place).

    ``gains``: a joint -> (kp, kd) mapping, or the name of a :data:`SERVO_SCHEMES` entry (whose joint armature,
    if it sets one, is written into the model too).

    Servo torque ``clip(kp * (ctrl - q) - kd * qdot, -limit, limit)`` with the joint's torque limit
    (``actuatorfrcrange``, or the built-in model's where a file leaves it unset); ``ctrl`` is the
    target joint angle and is not clipped to the joint range. Keyframes get their joint angles as
    ``ctrl`` so that resetting to a keyframe holds its pose.
    """
    if isinstance(gains, str):
        scheme = servo_scheme(gains)
        gains = scheme.gains
        for joint, armature in (scheme.armature or {}).items():
            spec.joint(joint).armature = armature
    kp, kd = pd_gain_arrays(gains)
    for actuator in list(spec.actuators):
        spec.delete(actuator)
    limits = torque_limits()
    for i, name in enumerate(G1_JOINT_NAMES):
        joint = spec.joint(name)
        limit = joint.actfrcrange[1] if joint.actfrclimited != mujoco.mjtLimited.mjLIMITED_FALSE else 0.0
        actuator = spec.add_actuator(name=name.removesuffix("_joint"), target=name,
                                     trntype=mujoco.mjtTrn.mjTRN_JOINT)
        actuator.set_to_position(kp=kp[i], kv=kd[i])
        actuator.ctrllimited = mujoco.mjtLimited.mjLIMITED_FALSE
        actuator.forcelimited = mujoco.mjtLimited.mjLIMITED_TRUE
        actuator.forcerange = [-(limit or limits[i]), limit or limits[i]]
    for key in spec.keys:
        if len(key.qpos) >= 7 + len(G1_JOINT_NAMES):
            key.ctrl = np.asarray(key.qpos)[7 : 7 + len(G1_JOINT_NAMES)]


def add_ground_plane(spec: mujoco.MjSpec, *, friction: float = 1.0) -> None:
    """Add an infinite checkered floor and a directional light (what a bare robot needs to stand)."""
    spec.add_texture(name="floor_checker", type=mujoco.mjtTexture.mjTEXTURE_2D,
                     builtin=mujoco.mjtBuiltin.mjBUILTIN_CHECKER, rgb1=[0.25, 0.3, 0.35], rgb2=[0.15, 0.2, 0.25],
                     width=256, height=256)
    material = spec.add_material(name="floor")
    material.textures[mujoco.mjtTextureRole.mjTEXROLE_RGB] = "floor_checker"
    material.texrepeat = [8, 8]
    material.texuniform = True
    spec.worldbody.add_geom(name="floor", type=mujoco.mjtGeom.mjGEOM_PLANE, size=[0, 0, 0.05], material="floor",
                            friction=[friction, 0.005, 0.0001])
    spec.worldbody.add_light(name="sun", pos=[0, 0, 4], dir=[0, 0, -1], type=mujoco.mjtLightType.mjLIGHT_DIRECTIONAL)


def stand_qpos(model: mujoco.MjModel) -> np.ndarray:
    """``qpos [36]`` of the ``stand`` keyframe (root position, wxyz quaternion, 29 joint angles)."""
    return model.key(STAND_KEYFRAME).qpos.copy()

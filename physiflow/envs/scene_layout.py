"""VLA scenes: a room with furniture and items around the G1, laid out and textured per episode.

The model holds a fixed pool of props (chairs, a sofa, tables, boxes and one body per item kind), room
walls, several floor and wall materials, lights and exo cameras. Each episode, :func:`sample_layout`
places the props consistently with the task's metadata (the chair to sit on under the seat position,
the target item of the instruction's colour at the item position), scatters distractors away from the
robot's path, and picks materials, tints, lights and camera placements; :func:`apply_layout` writes it
into the model without recompiling.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import mujoco
import numpy as np

from physiflow.motion.clip import Seat
from physiflow.motion.kinematics import SEAT_SETBACK
from physiflow.motion.synth import ITEMS
from physiflow.motion.tasks import task_spec
from physiflow.robot.g1 import EGO_CAMERA

SCENES = ("lab", "living_room")
COLOR_RGBA = {
    "red": (0.85, 0.1, 0.1), "green": (0.1, 0.7, 0.2), "blue": (0.1, 0.3, 0.9), "yellow": (0.95, 0.85, 0.1),
    "orange": (1.0, 0.5, 0.05), "purple": (0.55, 0.15, 0.7), "white": (0.95, 0.95, 0.95), "black": (0.08, 0.08, 0.08),
}  # fmt: skip
CHAIR_SEAT_HEIGHT = 0.42  # seat height of the chair body as built; lowered per episode to the task's seat
HIDDEN = np.array([0.0, 0.0, -20.0])  # where unused props wait (far below the floor, out of view)
FLOORS = ("floor_tile", "floor_wood", "floor_carpet", "floor_concrete")
WALLS = ("wall_paint", "wall_panel", "wall_brick")
WALL_SIDES = ((0, 1, 0.0), (0, -1, 0.0), (1, 0, math.pi / 2), (-1, 0, math.pi / 2))
"""Each room wall's side of the room centre (in units of the room's half size) and its yaw."""
PROPS = ("chair0", "chair1", "sofa", "table0", "table1", "box0", "box1", "box2")
SCENE_PROPS = {"lab": ("chair0", "chair1", "table0", "table1", "box0", "box1", "box2"),
               "living_room": ("chair0", "chair1", "sofa", "table0", "box0")}


def _material(spec: mujoco.MjSpec, name: str, builtin, rgb1, rgb2, repeat=(4, 4), mark=None) -> None:
    tex = spec.add_texture(name=f"{name}_tex", type=mujoco.mjtTexture.mjTEXTURE_2D, builtin=builtin,
                           rgb1=rgb1, rgb2=rgb2, width=128, height=128)
    if mark is not None:
        tex.mark, tex.markrgb = mujoco.mjtMark.mjMARK_EDGE, mark
    mat = spec.add_material(name=name)
    mat.textures[mujoco.mjtTextureRole.mjTEXROLE_RGB] = f"{name}_tex"
    mat.texrepeat, mat.texuniform = list(repeat), True


def _box(body, name, half, pos, material="prop"):
    body.add_geom(name=name, type=mujoco.mjtGeom.mjGEOM_BOX, size=half, pos=pos, material=material)


def _add_chair(world, name: str, *, sofa: bool = False) -> None:
    body = world.add_body(name=name, pos=HIDDEN)
    width = 0.6 if sofa else 0.22
    depth = 0.3 if sofa else 0.22
    h = CHAIR_SEAT_HEIGHT
    _box(body, f"{name}_seat", [depth, width, 0.03 if not sofa else 0.1], [0, 0, h - (0.03 if not sofa else 0.1)],
         f"{name}_mat")
    _box(body, f"{name}_back", [0.03 if not sofa else 0.12, width, 0.25], [-depth, 0, h + 0.25], f"{name}_mat")
    if not sofa:
        for i, (x, y) in enumerate([(0.19, 0.19), (0.19, -0.19), (-0.19, 0.19), (-0.19, -0.19)]):
            body.add_geom(name=f"{name}_leg{i}", type=mujoco.mjtGeom.mjGEOM_CYLINDER, size=[0.02, h / 2],
                          pos=[x, y, h / 2 - 0.03], material=f"{name}_mat")
    else:
        _box(body, f"{name}_base", [depth, width, (h - 0.2) / 2], [0, 0, (h - 0.2) / 2], f"{name}_mat")


def _add_table(world, name: str) -> None:
    body = world.add_body(name=name, pos=HIDDEN)
    _box(body, f"{name}_top", [0.5, 0.35, 0.02], [0, 0, 0.74], f"{name}_mat")
    for i, (x, y) in enumerate([(0.45, 0.3), (0.45, -0.3), (-0.45, 0.3), (-0.45, -0.3)]):
        body.add_geom(name=f"{name}_leg{i}", type=mujoco.mjtGeom.mjGEOM_CYLINDER, size=[0.025, 0.36],
                      pos=[x, y, 0.36], material=f"{name}_mat")


def _add_item(world, kind: str) -> None:
    body = world.add_body(name=f"item_{kind}", pos=HIDDEN)
    mat = f"item_{kind}_mat"
    geom = mujoco.mjtGeom
    shapes = {
        "box": [(geom.mjGEOM_BOX, [0.15, 0.15, 0.15], [0, 0, 0.15])],
        "ball": [(geom.mjGEOM_SPHERE, [0.15, 0, 0], [0, 0, 0.15])],
        "bottle": [(geom.mjGEOM_CYLINDER, [0.05, 0.15, 0], [0, 0, 0.15]), (geom.mjGEOM_CYLINDER, [0.02, 0.04, 0],
                                                                          [0, 0, 0.34])],
        "cone": [(geom.mjGEOM_CYLINDER, [0.14, 0.02, 0], [0, 0, 0.02]), (geom.mjGEOM_CAPSULE, [0.05, 0.2, 0],
                                                                         [0, 0, 0.25])],
        "plant": [(geom.mjGEOM_CYLINDER, [0.12, 0.12, 0], [0, 0, 0.12]), (geom.mjGEOM_SPHERE, [0.22, 0, 0],
                                                                          [0, 0, 0.42])],
        "lamp": [(geom.mjGEOM_CYLINDER, [0.15, 0.02, 0], [0, 0, 0.02]), (geom.mjGEOM_CYLINDER, [0.02, 0.6, 0],
                                                                         [0, 0, 0.62]),
                 (geom.mjGEOM_SPHERE, [0.12, 0, 0], [0, 0, 1.25])],
        "bucket": [(geom.mjGEOM_CYLINDER, [0.15, 0.16, 0], [0, 0, 0.16])],
        "backpack": [(geom.mjGEOM_BOX, [0.12, 0.18, 0.24], [0, 0, 0.24])],
    }
    for i, (kind_type, size, pos) in enumerate(shapes[kind]):
        body.add_geom(name=f"item_{kind}_{i}", type=kind_type, size=size, pos=pos, material=mat)


def add_scene(spec: mujoco.MjSpec, *, num_exo: int = 1, image_size: int = 224) -> None:
    """Add the room, the prop pool, materials, lights and exo cameras to a G1 spec (in place)."""
    builtin = mujoco.mjtBuiltin
    chk, grad, flat = builtin.mjBUILTIN_CHECKER, builtin.mjBUILTIN_GRADIENT, builtin.mjBUILTIN_FLAT
    _material(spec, "floor_tile", chk, [0.8, 0.8, 0.78], [0.6, 0.6, 0.62], (10, 10), mark=[0.3, 0.3, 0.3])
    _material(spec, "floor_wood", grad, [0.55, 0.36, 0.2], [0.35, 0.22, 0.12], (14, 2))
    _material(spec, "floor_carpet", chk, [0.4, 0.3, 0.3], [0.42, 0.32, 0.32], (40, 40))
    _material(spec, "floor_concrete", flat, [0.5, 0.5, 0.5], [0.5, 0.5, 0.5])
    _material(spec, "wall_paint", flat, [0.9, 0.9, 0.85], [0.9, 0.9, 0.85])
    _material(spec, "wall_panel", grad, [0.8, 0.75, 0.65], [0.6, 0.55, 0.45], (6, 1))
    _material(spec, "wall_brick", chk, [0.6, 0.3, 0.2], [0.55, 0.28, 0.2], (20, 10), mark=[0.8, 0.8, 0.8])
    for name in [*PROPS, *(f"item_{k}" for k in ITEMS)]:
        spec.add_material(name=f"{name}_mat", rgba=[0.5, 0.5, 0.5, 1.0])
    world = spec.worldbody
    world.add_geom(name="floor", type=mujoco.mjtGeom.mjGEOM_PLANE, size=[0, 0, 0.05], material="floor_tile")
    for i, (_, _, yaw) in enumerate(WALL_SIDES):  # world geoms: their orientation is fixed when compiled
        world.add_geom(name=f"wall{i}", type=mujoco.mjtGeom.mjGEOM_BOX, size=[15.0, 0.05, 1.5],
                       pos=[0, 6.0, 1.5], quat=_yaw_quat(yaw), material="wall_paint")
    for name in PROPS:
        if name.startswith("table"):
            _add_table(world, name)
        elif name.startswith("box"):
            body = world.add_body(name=name, pos=HIDDEN)
            _box(body, f"{name}_geom", [0.25, 0.25, 0.25], [0, 0, 0.25], f"{name}_mat")
        else:
            _add_chair(world, name, sofa=name == "sofa")
    for kind in ITEMS:
        _add_item(world, kind)
    for i in range(2):
        world.add_light(name=f"light{i}", pos=[0, 0, 2.8], dir=[0, 0, -1], diffuse=[0.6, 0.6, 0.6],
                        castshadow=False)
    for i in range(num_exo):
        world.add_camera(name=f"exo{i}", pos=[3, 0, 1.5], fovy=60)
    spec.visual.global_.offwidth = max(spec.visual.global_.offwidth, image_size)
    spec.visual.global_.offheight = max(spec.visual.global_.offheight, image_size)
    spec.visual.quality.offsamples = 0
    spec.visual.headlight.ambient = [0.3, 0.3, 0.3]


@dataclass
class Layout:
    """One episode's scene: body poses, materials, tints, lights and exo cameras."""

    scene: str
    bodies: dict[str, tuple[np.ndarray, float]] = field(default_factory=dict)  # name -> (position, yaw)
    colors: dict[str, tuple[float, float, float]] = field(default_factory=dict)  # material -> rgb
    floor: str = FLOORS[0]
    wall: str = WALLS[0]
    room_center: np.ndarray = field(default_factory=lambda: np.zeros(2))
    room_half: float = 5.0
    lights: list[tuple[np.ndarray, float]] = field(default_factory=list)  # (position, intensity)
    cameras: list[tuple[np.ndarray, np.ndarray]] = field(default_factory=list)  # (position, look-at point)


def _far_from(point: np.ndarray, path: np.ndarray, keep: list[np.ndarray], clearance: float) -> bool:
    if path.size and np.min(np.linalg.norm(path - point, axis=1)) < clearance:
        return False
    return all(np.linalg.norm(point - k) >= clearance for k in keep)


def _distance_to_wall(point: np.ndarray, direction: np.ndarray, layout: Layout, *, margin: float) -> float:
    """Distance from ``point`` along the unit ``direction`` to ``margin`` inside the room's walls."""
    limit = layout.room_half - margin
    offset = point - layout.room_center
    steps = [((limit if d > 0 else -limit) - o) / d for o, d in zip(offset, direction, strict=True) if abs(d) > 1e-9]
    return float(min(steps))


EGO_PITCH_DEG = 30.0
"""The scenes' ego camera: degrees down from the torso's horizontal (the G1 MJCF mounts it at 47.6), and ...
"""
EGO_FOVY_DEG = 90.0
"""... its vertical field of view (the MJCF's: 58): chosen with ``python -m physiflow.bench ego_view`` so that the
navigation tasks' goal objects are in the first ego image of most episodes."""
EXO_AZIMUTH_DEG = 35.0
"""Exo cameras stand behind the robot's start (its heading is +x), up to this far to either side."""
SEAT_BODY = "chair0"  # the chair a seated task's motion sits on


def seat_pose(seat: Seat) -> tuple[np.ndarray, float]:
    """Where the chair body goes for ``seat``: ``(position [3], yaw)``, :data:`SEAT_SETBACK` behind the point
    where the pelvis sits, lowered into the floor so that the top of its seat is at the seat's height."""
    x = seat.x - SEAT_SETBACK * np.cos(seat.yaw)
    y = seat.y - SEAT_SETBACK * np.sin(seat.yaw)
    return np.array([x, y, seat.height - CHAIR_SEAT_HEIGHT]), seat.yaw


def add_seat(spec: mujoco.MjSpec) -> None:
    """The seated tasks' chair (hidden until :func:`place_seat` moves it), in a scene with no other props."""
    spec.add_material(name=f"{SEAT_BODY}_mat", rgba=[0.5, 0.35, 0.2, 1.0])
    _add_chair(spec.worldbody, SEAT_BODY)


def place_seat(model: mujoco.MjModel, seat: Seat | None) -> None:
    """Put the chair at ``seat`` (``None``: hide it)."""
    _place_body(model, SEAT_BODY, *(seat_pose(seat) if seat is not None else (HIDDEN, 0.0)))


def _place_body(model: mujoco.MjModel, name: str, pos: np.ndarray, yaw: float) -> None:
    body = model.body(name).id
    model.body_pos[body] = pos
    model.body_quat[body] = _yaw_quat(yaw)


def sample_layout(rng: np.random.RandomState, metadata: dict, path: np.ndarray, *, scene: str | None = None,
                  num_exo: int = 1) -> Layout:
    """A layout consistent with the task ``metadata``; distractors stay 0.9 m away from ``path [T, 2]``."""
    scene = scene or SCENES[rng.randint(len(SCENES))]
    if scene not in SCENES:
        raise ValueError(f"unknown scene {scene!r}; expected one of {list(SCENES)}")
    layout = Layout(scene=scene, floor=FLOORS[rng.randint(len(FLOORS))], wall=WALLS[rng.randint(len(WALLS))])
    keep: list[np.ndarray] = []
    task = metadata["task"]
    if task_spec(task).seated:
        layout.bodies[SEAT_BODY] = seat_pose(Seat.of_metadata(metadata))
        keep.append(np.asarray(metadata["seat_position"]))
        layout.colors["chair0_mat"] = COLOR_RGBA[metadata["color"]]
    if "item_position" in metadata:
        item = f"item_{metadata['item']}"
        layout.bodies[item] = (np.append(metadata["item_position"], 0.0), rng.uniform(-np.pi, np.pi))
        layout.colors[f"item_{metadata['item']}_mat"] = COLOR_RGBA[metadata["color"]]
        keep.append(np.asarray(metadata["item_position"]))
    extent = np.concatenate([path, np.array(keep).reshape(-1, 2), np.zeros((1, 2))])
    layout.room_center = (extent.min(0) + extent.max(0)) / 2
    layout.room_half = float(max(3.5, np.abs(extent - layout.room_center).max() + 2.5))
    target = np.append(extent.mean(0), 0.6)
    for _ in range(num_exo):  # inside the room, behind the start, looking at the task area, nothing in front
        dist, direction = 0.0, np.zeros(2)
        while dist < 1.5:
            angle = math.pi + math.radians(rng.uniform(-EXO_AZIMUTH_DEG, EXO_AZIMUTH_DEG))
            direction = np.array([math.cos(angle), math.sin(angle)])
            dist = min(rng.uniform(3.0, 5.0), _distance_to_wall(target[:2], direction, layout, margin=0.4))
        pos = np.append(target[:2] + dist * direction, rng.uniform(1.6, 2.6))
        layout.cameras.append((pos, target + np.append(rng.uniform(-0.3, 0.3, 2), 0.0)))
        keep.extend(pos[:2] + t * (target[:2] - pos[:2]) for t in (0.0, 0.25, 0.5))
    others = [c for c in COLOR_RGBA if c != metadata.get("color")]
    distractors = [p for p in SCENE_PROPS[scene] if p not in layout.bodies]
    distractors += [f"item_{k}" for k in ITEMS if f"item_{k}" not in layout.bodies and rng.rand() < 0.4]
    for name in distractors:
        for _ in range(30):
            point = layout.room_center + rng.uniform(-1, 1, size=2) * (layout.room_half - 0.6)
            if _far_from(point, path, keep, 0.9):
                layout.bodies[name] = (np.append(point, 0.0), rng.uniform(-np.pi, np.pi))
                keep.append(point)
                # a distractor never shares the target's colour, so the instruction stays unambiguous
                layout.colors[f"{name}_mat"] = COLOR_RGBA[others[rng.randint(len(others))]]
                break
    layout.lights = [(np.append(layout.room_center + rng.uniform(-2, 2, 2), rng.uniform(2.2, 2.9)),
                      rng.uniform(0.3, 0.7)) for _ in range(2)]
    return layout


def _yaw_quat(yaw: float) -> np.ndarray:
    return np.array([math.cos(yaw / 2), 0.0, 0.0, math.sin(yaw / 2)])


def look_at_quat(pos: np.ndarray, target: np.ndarray) -> np.ndarray:
    """wxyz orientation of a MuJoCo camera at ``pos`` looking at ``target`` (camera -z forward, +y up)."""
    forward = target - pos
    forward /= np.linalg.norm(forward)
    right = np.cross(forward, [0.0, 0.0, 1.0])
    right /= np.linalg.norm(right)
    up = np.cross(right, forward)
    rot = np.stack([right, up, -forward], axis=1)
    quat = np.empty(4)
    mujoco.mju_mat2Quat(quat, rot.reshape(-1))
    return quat


def apply_layout(model: mujoco.MjModel, layout: Layout) -> None:
    """Write ``layout`` into ``model`` (body poses, materials, tints, walls, lights, cameras)."""
    for name in [*PROPS, *(f"item_{k}" for k in ITEMS)]:
        _place_body(model, name, *layout.bodies.get(name, (HIDDEN, 0.0)))
    for material, rgb in layout.colors.items():
        model.mat_rgba[model.material(material).id, :3] = rgb
    model.geom_matid[model.geom("floor").id] = model.material(layout.floor).id
    for i, (dx, dy, _) in enumerate(WALL_SIDES):
        geom = model.geom(f"wall{i}").id
        model.geom_pos[geom] = [*(layout.room_center + layout.room_half * np.array([dx, dy])), 1.5]
        model.geom_matid[geom] = model.material(layout.wall).id
    for i, (pos, intensity) in enumerate(layout.lights):
        light = model.light(f"light{i}").id
        model.light_pos[light] = pos
        model.light_diffuse[light] = intensity
    for i, (pos, target) in enumerate(layout.cameras):
        camera = model.camera(f"exo{i}").id
        model.cam_pos[camera] = pos
        model.cam_quat[camera] = look_at_quat(pos, target)


def ego_camera_quat(pitch_deg: float) -> np.ndarray:
    """wxyz orientation, in its body's frame, of an ego camera that looks along the body's +x pitched down by
    ``pitch_deg`` (negative: up), with the image's right along the body's -y."""
    check_camera_pitch(pitch_deg)
    pitch = math.radians(pitch_deg)
    right = np.array([0.0, -1.0, 0.0])
    up = np.array([math.sin(pitch), 0.0, math.cos(pitch)])
    rot = np.stack([right, up, np.cross(right, up)], axis=1)  # camera x, y, z (z = backward) as columns
    quat = np.empty(4)
    mujoco.mju_mat2Quat(quat, rot.reshape(-1))
    return quat


def camera_pitch_deg(model: mujoco.MjModel, camera: str) -> float:
    """How far ``camera`` looks down from its body's horizontal plane (degrees; the body upright)."""
    rot = np.empty(9)
    mujoco.mju_quat2Mat(rot, model.cam_quat[model.camera(camera).id])
    forward = -rot.reshape(3, 3)[:, 2]
    return math.degrees(math.asin(-forward[2]))


def check_camera_pitch(pitch_deg: float, *, name: str = "ego_pitch_deg") -> None:
    if not -90.0 < pitch_deg < 90.0:
        raise ValueError(f"{name} must lie strictly between -90 and 90 degrees, got {pitch_deg!r}")


def check_camera_fovy(fovy_deg: float, *, name: str = "ego_fovy_deg") -> None:
    if not 0.0 < fovy_deg < 180.0:
        raise ValueError(f"{name} must lie strictly between 0 and 180 degrees, got {fovy_deg!r}")


def set_camera(model: mujoco.MjModel, camera: str, *, pitch_deg: float | None, fovy_deg: float | None) -> None:
    """Re-aim ``camera`` (a body-mounted camera looking along its body's +x) at ``pitch_deg`` down and give it
    ``fovy_deg``; ``None`` keeps the model's value."""
    index = model.camera(camera).id
    if pitch_deg is not None:
        model.cam_quat[index] = ego_camera_quat(pitch_deg)
    if fovy_deg is not None:
        check_camera_fovy(fovy_deg)
        model.cam_fovy[index] = fovy_deg


def image_coordinates(points: np.ndarray, cam_pos: np.ndarray, cam_mat: np.ndarray, fovy_deg: float,
                      aspect: float = 1.0) -> tuple[np.ndarray, np.ndarray]:
    """Pinhole projection of world points ``points [N, 3]`` into the image of a camera at ``cam_pos [3]`` with
    orientation ``cam_mat [3, 3]`` (MuJoCo's ``cam_xmat``: columns right, up, backward), vertical field of view
    ``fovy_deg`` and width/height ``aspect``: ``(uv [N, 2], depth [N])``, where ``u`` runs from -1 (left edge)
    to 1 (right edge) and ``v`` from -1 (top row) to 1 (bottom row), as a rendered image's columns and rows
    (:func:`~physiflow.modules.vision.coordinate_grid`); ``depth`` is the distance along the view axis
    (not positive: behind the camera, where ``uv`` is meaningless)."""
    local = (np.atleast_2d(points) - cam_pos) @ cam_mat.reshape(3, 3)  # camera frame coordinates
    depth = -local[:, 2]
    half = math.tan(math.radians(fovy_deg) / 2)
    with np.errstate(divide="ignore", invalid="ignore"):
        uv = np.stack([local[:, 0] / (aspect * half * depth), -local[:, 1] / (half * depth)], axis=1)
    return uv, depth


def in_camera_view(points: np.ndarray, cam_pos: np.ndarray, cam_mat: np.ndarray, fovy_deg: float,
                   aspect: float = 1.0) -> np.ndarray:
    """Whether each world point ``points [N, 3]`` projects inside the camera's image (see
    :func:`image_coordinates`): ``[N]`` bool."""
    return _within_image(*image_coordinates(points, cam_pos, cam_mat, fovy_deg, aspect))


def _within_image(uv: np.ndarray, depth: np.ndarray) -> np.ndarray:
    """``[N]`` bool: in front of the camera and inside the image (:func:`image_coordinates`' output)."""
    with np.errstate(invalid="ignore"):
        return (np.abs(uv) <= 1).all(axis=1) & (depth > 0)


ITEM_CENTRE_HEIGHT = 0.15  # the items' bodies are built about this high (a box's, a ball's, a bucket's centre)


def goal_object_point(metadata: dict) -> np.ndarray | None:
    """The world point ``[3]`` of the object a task's instruction names (its item's centre, or the seat of its
    chair), or ``None`` for a task that names none."""
    if "item_position" in metadata:
        return np.append(metadata["item_position"], ITEM_CENTRE_HEIGHT)
    if task_spec(metadata["task"]).seated:
        return np.append(metadata["seat_position"], metadata["seat_height"])
    return None


def ego_camera_poses(model: mujoco.MjModel, qpos: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The ego camera's world position ``[N, 3]`` and orientation ``[N, 3, 3]`` (MuJoCo's ``cam_xmat``: columns
    right, up, backward) with the robot at each ``qpos [N, >=36]`` (root position, wxyz quaternion, joints)."""
    qpos = np.atleast_2d(qpos)
    data, camera = mujoco.MjData(model), model.camera(EGO_CAMERA).id
    pos, mat = np.zeros((len(qpos), 3)), np.zeros((len(qpos), 3, 3))
    for i, q in enumerate(qpos):
        data.qpos[: len(q)] = q
        mujoco.mj_kinematics(model, data)
        mujoco.mj_camlight(model, data)
        pos[i], mat[i] = data.cam_xpos[camera], data.cam_xmat[camera].reshape(3, 3)
    return pos, mat


def ego_image_points(model: mujoco.MjModel, qpos: np.ndarray, points: np.ndarray) -> tuple[np.ndarray,
                                                                                           np.ndarray]:
    """Where each world point ``points [N, 3]`` lies in the ego camera's square image with the robot at the
    matching ``qpos [N, >=36]`` (root position, wxyz quaternion, joints): ``(uv [N, 2], inside [N])``
    (:func:`image_coordinates`; ``inside``: in front of the camera and within the image)."""
    qpos, points = np.atleast_2d(qpos), np.atleast_2d(points)
    if len(qpos) != len(points):
        raise ValueError(f"qpos and points: one point per pose, got {len(qpos)} poses and {len(points)} points")
    fovy = float(model.cam_fovy[model.camera(EGO_CAMERA).id])
    uv, inside = np.zeros((len(qpos), 2)), np.zeros(len(qpos), dtype=bool)
    for i, (cam_pos, cam_mat, point) in enumerate(zip(*ego_camera_poses(model, qpos), points, strict=True)):
        projected, depth = image_coordinates(point[None], cam_pos, cam_mat, fovy)
        uv[i], inside[i] = projected[0], _within_image(projected, depth)[0]
    return uv, inside


MAX_POINTED_RANGE_M = 8.0
""":func:`image_point_on_plane` keeps a ray that meets its plane farther than this (or never) at this range: beyond
any of the scenes' rooms."""


def image_point_on_plane(uv: np.ndarray, cam_pos: np.ndarray, cam_mat: np.ndarray, fovy_deg: float,
                         height: np.ndarray | float, aspect: float = 1.0) -> np.ndarray:
    """The inverse of :func:`image_coordinates` for points at a known height: where the rays through image positions
    ``uv [N, 2]`` of cameras at ``cam_pos [N, 3]`` with orientations ``cam_mat [N, 3, 3]`` meet the horizontal plane
    ``z = height`` (m; a scalar or ``[N]``), ``[N, 3]`` world points (see :data:`MAX_POINTED_RANGE_M`)."""
    uv, cam_pos, cam_mat = np.atleast_2d(uv), np.atleast_2d(cam_pos), np.asarray(cam_mat).reshape(-1, 3, 3)
    half = math.tan(math.radians(fovy_deg) / 2)
    local = np.stack([uv[:, 0] * aspect * half, -uv[:, 1] * half, -np.ones(len(uv))], axis=1)
    ray = np.einsum("nij,nj->ni", cam_mat, local)
    ray /= np.linalg.norm(ray, axis=1, keepdims=True)
    drop = np.broadcast_to(np.asarray(height, dtype=float), (len(uv),)) - cam_pos[:, 2]
    with np.errstate(divide="ignore", invalid="ignore"):
        distance = np.where(ray[:, 2] * drop > 0, drop / ray[:, 2], np.inf)
    flat = np.linalg.norm(ray[:, :2], axis=1).clip(1e-9)
    distance = np.minimum(distance, MAX_POINTED_RANGE_M / flat)
    return cam_pos + distance[:, None] * ray


def ego_view_contains(model: mujoco.MjModel, qpos: np.ndarray, point: np.ndarray) -> bool:
    """Whether ``point [3]`` is inside the ego camera's square image with the robot at ``qpos``."""
    return bool(ego_image_points(model, qpos, point)[1][0])

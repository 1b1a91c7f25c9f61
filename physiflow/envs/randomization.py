"""Domain randomisation of the G1 physics, sampled per episode from a seeded generator.

Each field is a ``(low, high)`` range sampled uniformly; ranges equal to the nominal value switch a
term off. :data:`NO_RANDOMIZATION` is the identity; :class:`DomainRandomization()` the training default.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import mujoco
import numpy as np

from physiflow.envs.physics import G1Indices


@dataclass(frozen=True)
class DomainRandomization:
    """Per-episode physical randomisation and disturbances (all ranges are uniform ``(low, high)``)."""

    friction: tuple[float, float] = (0.5, 1.25)  # scale of every geom's sliding friction
    link_mass: tuple[float, float] = (0.9, 1.1)  # scale of each body's mass (and inertia), per body
    com_offset: tuple[float, float] = (-0.02, 0.02)  # offset of the torso's centre of mass (m), per axis
    kp_scale: tuple[float, float] = (0.9, 1.1)  # scale of the servo stiffness, per joint
    kd_scale: tuple[float, float] = (0.9, 1.1)  # scale of the servo damping, per joint
    motor_strength: tuple[float, float] = (0.9, 1.1)  # scale of servo torque and torque limit, per joint
    action_delay_steps: tuple[int, int] = (0, 1)  # control steps between a policy action and its effect
    push_interval_s: tuple[float, float] = (2.0, 4.0)  # time between pushes of the pelvis
    push_velocity: float = 0.5  # largest horizontal velocity change of a push (m/s); 0 = no pushes
    observation_noise: float = 0.01  # std of Gaussian noise on proprioception (relative units, see task)

    def sample(self, rng: np.random.RandomState, num_joints: int, num_bodies: int) -> dict[str, np.ndarray]:
        """Draw one episode's parameters."""
        return {
            "friction": np.array([rng.uniform(*self.friction)]),
            "link_mass": rng.uniform(*self.link_mass, size=num_bodies),
            "com_offset": rng.uniform(*self.com_offset, size=3),
            "kp_scale": rng.uniform(*self.kp_scale, size=num_joints),
            "kd_scale": rng.uniform(*self.kd_scale, size=num_joints),
            "motor_strength": rng.uniform(*self.motor_strength, size=num_joints),
            "action_delay": np.array([rng.randint(self.action_delay_steps[0], self.action_delay_steps[1] + 1)]),
        }


NO_RANDOMIZATION = DomainRandomization(
    friction=(1.0, 1.0), link_mass=(1.0, 1.0), com_offset=(0.0, 0.0), kp_scale=(1.0, 1.0), kd_scale=(1.0, 1.0),
    motor_strength=(1.0, 1.0), action_delay_steps=(0, 0), push_velocity=0.0, observation_noise=0.0,
)  # fmt: skip


@dataclass
class NominalModel:
    """The physics model's nominal values, saved once so that every episode randomises from them."""

    geom_friction: np.ndarray
    body_mass: np.ndarray
    body_inertia: np.ndarray
    body_ipos: np.ndarray
    gainprm: np.ndarray
    biasprm: np.ndarray
    forcerange: np.ndarray
    pair_friction: np.ndarray = field(default_factory=lambda: np.zeros((0, 5)))
    floor_pairs: np.ndarray = field(default_factory=lambda: np.zeros(0, dtype=int))  # explicit pairs with the floor
    robot_bodies: np.ndarray = field(default_factory=lambda: np.zeros(0, dtype=int))
    actuators: np.ndarray = field(default_factory=lambda: np.zeros(0, dtype=int))
    torso: int = 0

    @classmethod
    def of(cls, model: mujoco.MjModel) -> NominalModel:
        index = G1Indices.of(model)
        m = model
        actuators = np.arange(m.nu)[index.actuators]
        floor = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_GEOM, "floor")
        floor_pairs = np.flatnonzero((m.pair_geom1 == floor) | (m.pair_geom2 == floor)) if floor >= 0 else []
        return cls(m.geom_friction.copy(), m.body_mass.copy(), m.body_inertia.copy(), m.body_ipos.copy(),
                   m.actuator_gainprm.copy(), m.actuator_biasprm.copy(), m.actuator_forcerange.copy(),
                   m.pair_friction.copy(), np.asarray(floor_pairs, dtype=int), index.bodies, actuators, index.torso)


def apply_randomization(m: mujoco.MjModel, nominal: NominalModel, params: dict[str, np.ndarray]) -> None:
    """Write one episode's parameters into the model ``m`` (from the nominal values)."""
    m.geom_friction[:] = nominal.geom_friction
    m.geom_friction[:, 0] *= params["friction"][0]
    m.pair_friction[:] = nominal.pair_friction  # explicit floor pairs (a contact preset) carry their own friction
    m.pair_friction[nominal.floor_pairs, :2] *= params["friction"][0]
    bodies, acts = nominal.robot_bodies, nominal.actuators
    m.body_mass[:] = nominal.body_mass
    m.body_inertia[:] = nominal.body_inertia
    m.body_mass[bodies] *= params["link_mass"]
    m.body_inertia[bodies] *= params["link_mass"][:, None]
    m.body_ipos[:] = nominal.body_ipos
    m.body_ipos[nominal.torso] += params["com_offset"]
    strength = params["motor_strength"]
    m.actuator_gainprm[:] = nominal.gainprm
    m.actuator_biasprm[:] = nominal.biasprm
    m.actuator_forcerange[:] = nominal.forcerange
    m.actuator_gainprm[acts, 0] *= params["kp_scale"] * strength
    m.actuator_biasprm[acts, 1] *= params["kp_scale"] * strength
    m.actuator_biasprm[acts, 2] *= params["kd_scale"] * strength
    m.actuator_forcerange[acts] *= strength[:, None]


def privileged_vector(params: dict[str, np.ndarray]) -> np.ndarray:
    """The randomised parameters as the teacher sees them (13 numbers: means of per-joint scales)."""
    return np.concatenate([
        params["friction"], [params["link_mass"].mean()], params["com_offset"], [params["kp_scale"].mean()],
        [params["kd_scale"].mean()], [params["motor_strength"].mean()], params["action_delay"].astype(float),
        [params["link_mass"].std()], [params["kp_scale"].std()], [params["motor_strength"].std()],
        [params["kd_scale"].std()],
    ])  # fmt: skip

"""``WarpPhysicsBatch``: N G1 simulations as one MuJoCo Warp model and data (``nworld = N``), the GPU path.

It has :class:`~physiflow.envs.batch.PhysicsBatch`'s interface, so :class:`~physiflow.envs.TrackingEnv` runs the
same torch task code on either (``make_env("tracking", backend="warp", ...)``):

* the state the task reads (``qpos``, ``qvel``, key-body positions, pelvis and anchor rotations, feet velocities,
  time) comes from zero-copy torch views of the Warp arrays (``wp.to_torch``), copied once per control step
  into float64 ``[N, ...]`` tensors on the env's device;
* the PD targets are written in place into the ``ctrl`` view;
* a control step runs the physics as dm_control does (``step2``, ``substeps - 1`` full steps, ``step1``), on
  CUDA as one captured CUDA graph (plain kernel launches on CPU);
* domain randomisation writes per-world model fields (friction, masses, inertia, centre of mass, servo gains,
  torque limits; the chair's pose): the nominal C model is randomised by the C backend's own
  :func:`~physiflow.envs.randomization.apply_randomization` and the fields are copied into that world's row;
* a reset is MuJoCo Warp's masked ``reset_data`` followed by the rows' states and one ``forward``.

Differences from the C backend: float32 state (a body that starts exactly at a surface, distance 0, may be in
contact in one and not the other, so such a first step can differ by a few hundredths); a world whose state
or speed blows up is reported diverged (MuJoCo Warp does not reset it as C MuJoCo does). Install
with ``pip install physiflow[warp]`` (``mujoco-warp`` matches its ``mujoco`` version exactly).
"""

from __future__ import annotations

import copy
from collections.abc import Sequence

import mujoco
import numpy as np
import torch

from physiflow.envs.batch import joint_ranges, soft_joint_limits
from physiflow.envs.physics import G1Indices
from physiflow.envs.randomization import NominalModel, apply_randomization
from physiflow.envs.scene_layout import place_seat
from physiflow.motion.clip import Seat

RANDOMIZED_FIELDS = ("geom_friction", "body_mass", "body_inertia", "body_ipos", "actuator_gainprm",
                     "actuator_biasprm", "actuator_forcerange", "body_pos", "body_quat")
"""The MuJoCo Warp model fields given one row per world (what randomisation and the chair's pose write)."""
_RESTORED = ("qpos", "qvel", "act", "ctrl", "time", "qacc_warmstart")  # kept for worlds that do not step


def import_warp():
    """``(warp, mujoco_warp)``, or an ``ImportError`` saying how to install them."""
    try:
        import mujoco_warp
        import warp
    except ImportError as error:
        raise ImportError("the warp backend needs the optional extra: pip install 'physiflow[warp]' (mujoco-warp "
                          f"must match mujoco {mujoco.__version__} exactly)") from error
    return warp, mujoco_warp


def warp_device(device: torch.device) -> str:
    """The Warp device of a torch device (``"cpu"`` or ``"cuda:<index>"``)."""
    if device.type == "cpu":
        return "cpu"
    if device.type == "cuda":
        return f"cuda:{device.index or 0}"
    raise ValueError(f"the warp backend runs on 'cpu' or 'cuda', got device {device}")


class WarpPhysicsBatch:
    """``num_envs`` copies of ``model`` stepped together by MuJoCo Warp; see the module docstring.

    Args:
        model: the compiled G1 model (PD servos, at its timestep).
        num_envs: worlds (``nworld``).
        substeps: physics steps per control step.
        bodies, feet, anchor: as in :class:`~physiflow.envs.batch.PhysicsBatch`.
        device: the torch device of the state (its Warp twin runs the simulation).
        nconmax, njmax: MuJoCo Warp's contact and constraint capacities (per world); the defaults hold a
            standing, walking or sitting G1 on a floor with a chair.
    """

    def __init__(self, model: mujoco.MjModel, num_envs: int, *, substeps: int, bodies: np.ndarray, feet: np.ndarray,
                 anchor: int | None = None, device: str | torch.device = "cpu", nconmax: int = 64,
                 njmax: int = 256):
        if num_envs < 1 or substeps < 1:
            raise ValueError(f"num_envs and substeps must be >= 1, got {num_envs} and {substeps}")
        self.wp, self.mjw = import_warp()
        self.device = torch.device(device)
        self.num_envs, self.substeps = num_envs, substeps
        self.nominal_model = model
        self.index = G1Indices.of(model)
        self.bodies, self.feet = np.asarray(bodies), np.asarray(feet)
        self.anchor = self.index.pelvis if anchor is None else int(anchor)
        self._scratch = copy.copy(model)  # randomised per row, then copied into that world's fields
        self._scratch_data = mujoco.MjData(self._scratch)
        self._static_geoms = np.flatnonzero(model.body_weldid[model.geom_bodyid] == 0)  # fixed to the world
        self._nominal = NominalModel.of(model)
        self._wp_device = warp_device(self.device)
        with self.wp.ScopedDevice(self._wp_device):
            self.m = self.mjw.put_model(model, batch_sizes=dict.fromkeys(RANDOMIZED_FIELDS, num_envs))
            self.d = self.mjw.put_data(model, mujoco.MjData(model), nworld=num_envs, nconmax=nconmax, njmax=njmax)
            self._reset_mask = self.wp.zeros(num_envs, dtype=bool)
        self.data = {name: self.wp.to_torch(getattr(self.d, name)) for name in (
            *_RESTORED, "xpos", "xmat", "cvel", "actuator_velocity")}  # fmt: skip
        self.fields = {name: self.wp.to_torch(getattr(self.m, name)) for name in RANDOMIZED_FIELDS}
        self._joint_qpos = torch.as_tensor(np.concatenate([np.arange(7), np.arange(model.nq)[self.index.qpos]]),
                                           device=self.device)
        self._joint_qvel = torch.as_tensor(np.concatenate([np.arange(6), np.arange(model.nv)[self.index.qvel]]),
                                           device=self.device)
        self._actuators = torch.as_tensor(np.arange(model.nu)[self.index.actuators], device=self.device)
        self._graphs: dict[str, object] = {}
        self._fresh = torch.zeros(num_envs, dtype=torch.bool, device=self.device)  # started, not stepped yet
        self.state: dict[str, torch.Tensor] = {}
        self._forward()
        self._read()

    def __len__(self) -> int:
        return self.num_envs

    # ----------------------------------------------------------------- kernels (a CUDA graph each on CUDA)
    def _launch(self, name: str, fn) -> None:
        """``fn`` (MuJoCo Warp kernels) on the Warp device; on CUDA on torch's current stream (so that the torch
        writes before it and the reads after it are ordered), captured once as a CUDA graph and replayed."""
        if self.device.type != "cuda":
            with self.wp.ScopedDevice(self._wp_device):
                fn()
            return
        stream = self.wp.stream_from_torch(torch.cuda.current_stream(self.device))
        with self.wp.ScopedDevice(self._wp_device), self.wp.ScopedStream(stream):
            if name not in self._graphs:
                with self.wp.ScopedCapture() as capture:
                    fn()
                self._graphs[name] = capture.graph
            self.wp.capture_launch(self._graphs[name])

    def _advance(self) -> None:
        """One control step as dm_control's ``Physics.step`` runs it: ``step2``, the remaining substeps, then
        ``step1`` (positions and velocities up to date for the read)."""
        self.mjw.step2(self.m, self.d)
        for _ in range(self.substeps - 1):
            self.mjw.step(self.m, self.d)
        self.mjw.step1(self.m, self.d)

    def _forward(self) -> None:
        self._launch("forward", lambda: self.mjw.forward(self.m, self.d))

    def _read(self) -> None:
        d = self.data
        self.state = {
            "qpos": d["qpos"][:, self._joint_qpos].double(), "qvel": d["qvel"][:, self._joint_qvel].double(),
            "body_pos": d["xpos"][:, self.bodies].double(),
            "pelvis_rotation": d["xmat"][:, self.index.pelvis].reshape(-1, 3, 3).double(),
            "anchor_rotation": d["xmat"][:, self.anchor].reshape(-1, 3, 3).double(),
            "feet_vel": d["cvel"][:, self.feet, 3:5].double(), "time": d["time"].double(),
        }  # fmt: skip

    def _rows(self, rows) -> torch.Tensor:
        return torch.as_tensor(np.asarray(rows), dtype=torch.long, device=self.device)

    # ----------------------------------------------------------------- batch
    def step(self, targets, rows: np.ndarray | None = None) -> np.ndarray:
        """Hold the PD targets ``[N, 29]`` (a tensor or an array) for one control step of the worlds ``rows``
        (default: all; the others are put back as they were); returns which worlds diverged (``[N]`` bool: a
        non-finite state)."""
        targets = torch.as_tensor(targets, device=self.device, dtype=self.data["ctrl"].dtype)
        stepping = torch.ones(self.num_envs, dtype=torch.bool, device=self.device)
        held = None
        if rows is not None:
            stepping[:] = False
            stepping[self._rows(rows)] = True
            still = ~stepping
            held = {name: self.data[name][still].clone() for name in _RESTORED}
        self.data["ctrl"][:, self._actuators] = targets
        self.data["actuator_velocity"][self._fresh & stepping] = 0.0  # as C MuJoCo's first step, see set_targets
        self._fresh &= ~stepping
        self._launch("advance", self._advance)
        if held is not None:
            for name, value in held.items():
                self.data[name][still] = value
            self._launch("step1", lambda: self.mjw.step1(self.m, self.d))  # their derived quantities again
        previous = self.state
        self._read()
        if held is not None:  # the state of the worlds that did not step stays what it was
            self.state = {k: torch.where(still.reshape(-1, *[1] * (v.dim() - 1)), previous[k], v)
                          for k, v in self.state.items()}
        finite = torch.isfinite(self.state["qpos"]).all(1) & torch.isfinite(self.state["qvel"]).all(1)
        return (~finite).cpu().numpy()

    def too_fast(self, max_speed: float) -> np.ndarray:
        """``[N]``: worlds with a root or joint speed at or above ``max_speed`` (m/s, rad/s)."""
        return (~(self.state["qvel"].abs() < max_speed).all(dim=1)).cpu().numpy()

    def kick(self, rows: np.ndarray, velocity: np.ndarray) -> None:
        """Add ``velocity [len(rows), 2]`` to the root's horizontal velocity of the worlds ``rows`` (a push)."""
        if len(rows):
            qvel = self.data["qvel"]
            qvel[self._rows(rows), 0:2] += torch.as_tensor(velocity, device=self.device, dtype=qvel.dtype)

    def set_targets(self, rows: np.ndarray, targets: np.ndarray) -> None:
        """PD targets ``[len(rows), 29]`` of the worlds ``rows`` at the start of an episode; then, as the C
        backend (and dm_control's ``reset_context``) does, the forward dynamics without actuation, which the
        first step starts from. C MuJoCo's actuation-free forward leaves the actuator velocities at zero, so the
        first substep of an episode has no servo damping there; the worlds' first step reproduces that."""
        ctrl = self.data["ctrl"]
        index = self._rows(rows)
        ctrl[index[:, None], self._actuators[None, :]] = torch.as_tensor(targets, device=self.device,
                                                                         dtype=ctrl.dtype)
        actuation = int(self.mjw.DisableBit.ACTUATION)
        self.m.opt.disableflags |= actuation
        try:
            self._launch("forward_unactuated", lambda: self.mjw.forward(self.m, self.d))
        finally:
            self.m.opt.disableflags &= ~actuation
        self._fresh[index] = True
        self._read()

    def randomize(self, rows: np.ndarray, params: Sequence[dict[str, np.ndarray]]) -> None:
        """Write one episode's domain randomisation into the model fields of each world of ``rows``."""
        values = {name: [] for name in ("geom_friction", "body_mass", "body_inertia", "body_ipos",
                                         "actuator_gainprm", "actuator_biasprm", "actuator_forcerange")}
        for p in params:
            apply_randomization(self._scratch, self._nominal, p)
            for name, rows_of in values.items():
                rows_of.append(getattr(self._scratch, name).copy())
        self._write_rows(rows, values)

    def place_seats(self, rows: np.ndarray, seats: Sequence[Seat | None]) -> None:
        """Put the chair of each world of ``rows`` at its seat (``None``: hidden). MuJoCo Warp computes the
        world poses of geoms fixed to the world only when the data is made, so they are written here too."""
        values = {"body_pos": [], "body_quat": [], "geom_xpos": [], "geom_xmat": []}
        for seat in seats:
            place_seat(self._scratch, seat)
            mujoco.mj_kinematics(self._scratch, self._scratch_data)
            values["body_pos"].append(self._scratch.body_pos.copy())
            values["body_quat"].append(self._scratch.body_quat.copy())
            values["geom_xpos"].append(self._scratch_data.geom_xpos[self._static_geoms])
            values["geom_xmat"].append(self._scratch_data.geom_xmat[self._static_geoms].reshape(-1, 3, 3))
        self._write_rows(rows, values)

    def _write_rows(self, rows: np.ndarray, values: dict[str, list[np.ndarray]]) -> None:
        """Write each named array's per-row values (model fields, or the static geoms' world poses) in one copy."""
        if not len(rows):
            return
        index = self._rows(rows)
        for name, per_row in values.items():
            stacked = torch.as_tensor(np.stack(per_row), device=self.device)
            if name in self.fields:
                self.fields[name][index] = stacked.to(self.fields[name].dtype)
            else:  # the world poses of the geoms fixed to the world
                target = self.wp.to_torch(getattr(self.d, name))
                target[index[:, None], torch.as_tensor(self._static_geoms, device=self.device)] = stacked.to(
                    target.dtype)

    def reset(self, rows: np.ndarray, qpos: np.ndarray, qvel: np.ndarray) -> None:
        """Start the worlds ``rows`` at the robot states ``qpos [k, 36]``, ``qvel [k, 35]`` (time 0)."""
        index = self._rows(rows)
        mask = self.wp.to_torch(self._reset_mask)
        mask.zero_()
        mask[index] = True
        self._launch("reset", lambda: self.mjw.reset_data(self.m, self.d, self._reset_mask))
        d = self.data
        d["qpos"][index[:, None], self._joint_qpos[None, :]] = torch.as_tensor(qpos, device=self.device,
                                                                                dtype=d["qpos"].dtype)
        d["qvel"][index[:, None], self._joint_qvel[None, :]] = torch.as_tensor(qvel, device=self.device,
                                                                                dtype=d["qvel"].dtype)
        self._forward()
        self._read()

    def joint_ranges(self) -> tuple[np.ndarray, np.ndarray]:
        """The 29 joints' ranges ``(low [29], high [29])`` (rad)."""
        return joint_ranges(self.nominal_model)

    def soft_joint_limits(self, margin: float = 0.025) -> tuple[np.ndarray, np.ndarray]:
        """Joint ranges ``(low [29], high [29])`` shrunk by ``margin`` of their width at each end."""
        return soft_joint_limits(self.nominal_model, margin)

    def close(self) -> None:
        """Drop the captured graphs."""
        self._graphs.clear()


__all__ = ["RANDOMIZED_FIELDS", "WarpPhysicsBatch", "import_warp"]

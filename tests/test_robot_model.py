"""The built-in G1 model: parity with Unitree's MJCF, loaders, PD servos, standing."""

import mujoco
import numpy as np
import pytest

from physiflow.robot import (
    DEFAULT_PD_GAINS,
    EGO_CAMERA,
    G1_BODY_NAMES,
    G1_JOINT_NAMES,
    G1_SITE_NAMES,
    add_ground_plane,
    attach_pd_servos,
    g1_mjcf,
    g1_spec,
    load_g1_model,
    stand_qpos,
)


def _hinge_names(model: mujoco.MjModel) -> list[str]:
    return [model.joint(j).name for j in range(model.njnt) if model.jnt_type[j] != mujoco.mjtJoint.mjJNT_FREE]


def _random_configurations(model: mujoco.MjModel, n: int, seed: int) -> np.ndarray:
    rng = np.random.default_rng(seed)
    ranges = np.array([model.jnt_range[model.joint(j).id] for j in G1_JOINT_NAMES])
    return rng.uniform(ranges[:, 0], ranges[:, 1], size=(n, len(G1_JOINT_NAMES)))


def _body_positions(model: mujoco.MjModel, joint_configs: np.ndarray, root_quat: np.ndarray) -> np.ndarray:
    data = mujoco.MjData(model)
    ids = [model.body(b).id for b in G1_BODY_NAMES]
    out = []
    for q in joint_configs:
        data.qpos[:3] = [0.1, -0.2, 0.8]
        data.qpos[3:7] = root_quat
        data.qpos[7:] = q
        mujoco.mj_kinematics(model, data)
        out.append(data.xpos[ids].copy())
    return np.stack(out)


def test_builtin_model_has_the_g1_joints_bodies_sites_and_camera():
    model = load_g1_model()
    assert _hinge_names(model) == list(G1_JOINT_NAMES)
    assert [model.body(b).name for b in range(1, model.nbody)] == list(G1_BODY_NAMES)
    for site in G1_SITE_NAMES:
        assert model.site(site).id >= 0
    assert model.camera(EGO_CAMERA).id >= 0
    assert model.nu == 29
    assert model.opt.timestep == pytest.approx(0.001)
    # Collision geometry is primitives only: no meshes to collide or render.
    assert model.nmesh == 0


def test_body_positions_match_reference_over_random_configurations(reference_g1_path):
    ours, ref = load_g1_model(), load_g1_model(reference_g1_path)
    configs = _random_configurations(ours, 200, seed=0)
    quat = np.array([0.9, 0.1, -0.3, 0.2]) / np.linalg.norm([0.9, 0.1, -0.3, 0.2])
    err = np.linalg.norm(_body_positions(ours, configs, quat) - _body_positions(ref, configs, quat), axis=-1)
    assert err.shape == (200, 30)
    assert err.max() < 5e-3


def test_masses_ranges_and_torque_limits_match_reference(reference_g1_path):
    ours, ref = load_g1_model(), load_g1_model(reference_g1_path)
    assert ours.body_mass.sum() == pytest.approx(ref.body_mass.sum(), rel=0.01)
    for body in G1_BODY_NAMES:
        assert ours.body(body).mass[0] == pytest.approx(ref.body(body).mass[0], rel=0.05), body
    for joint in G1_JOINT_NAMES:
        a, b = ours.joint(joint).id, ref.joint(joint).id
        np.testing.assert_array_equal(ours.jnt_range[a], ref.jnt_range[b], err_msg=joint)
        np.testing.assert_array_equal(ours.jnt_actfrcrange[a], ref.jnt_actfrcrange[b], err_msg=joint)
        np.testing.assert_allclose(ours.jnt_axis[a], ref.jnt_axis[b], err_msg=joint)
        dof_a, dof_b = ours.jnt_dofadr[a], ref.jnt_dofadr[b]
        for field in ("dof_armature", "dof_frictionloss", "dof_damping"):
            assert getattr(ours, field)[dof_a] == pytest.approx(getattr(ref, field)[dof_b]), (field, joint)


def test_inertias_match_reference(reference_g1_path):
    ours, ref = load_g1_model(), load_g1_model(reference_g1_path)
    for body in G1_BODY_NAMES:
        a, b = ours.body(body).id, ref.body(body).id
        np.testing.assert_allclose(ours.body_inertia[a], ref.body_inertia[b], rtol=0.05, err_msg=body)
        np.testing.assert_allclose(ours.body_ipos[a], ref.body_ipos[b], atol=1e-4, err_msg=body)


def test_loading_a_model_with_missing_or_extra_joints_names_them(tmp_path):
    xml = (
        '<mujoco><worldbody><body name="pelvis"><freejoint/>'
        '<geom size="0.1"/><body name="a"><joint name="left_hip_pitch_joint"/><geom size="0.1"/></body>'
        '<body name="b"><joint name="tail_joint"/><geom size="0.1"/></body></body></worldbody></mujoco>'
    )
    path = tmp_path / "not_g1.xml"
    path.write_text(xml)
    with pytest.raises(ValueError, match=r"not_g1\.xml.*missing joints \['left_hip_roll_joint'.*tail_joint"):
        load_g1_model(path)
    with pytest.raises(FileNotFoundError, match=r"nowhere\.xml"):
        load_g1_model(tmp_path / "nowhere.xml")


def test_official_model_loads_and_takes_pd_servos(reference_g1_path):
    spec = g1_spec(reference_g1_path)
    attach_pd_servos(spec)
    model = spec.compile()
    assert [model.actuator(i).name for i in range(model.nu)] == [j.removesuffix("_joint") for j in G1_JOINT_NAMES]


def test_pd_servo_torque_is_the_clipped_pd_law():
    spec = g1_spec()
    attach_pd_servos(spec)
    model = spec.compile()
    data = mujoco.MjData(model)
    rng = np.random.default_rng(1)
    data.qpos[:] = stand_qpos(model)
    data.qvel[6:] = rng.normal(size=29)
    data.ctrl[:] = data.qpos[7:] + rng.normal(scale=0.5, size=29)
    mujoco.mj_forward(model, data)
    kp = np.array([DEFAULT_PD_GAINS[j][0] for j in G1_JOINT_NAMES])
    kd = np.array([DEFAULT_PD_GAINS[j][1] for j in G1_JOINT_NAMES])
    limit = model.actuator_forcerange[:, 1]
    expected = np.clip(kp * (data.ctrl - data.qpos[7:]) - kd * data.qvel[6:], -limit, limit)
    np.testing.assert_allclose(data.actuator_force, expected, rtol=1e-9, atol=1e-9)
    assert np.any(np.abs(expected) == limit)  # the test does exercise the torque limit


def test_stand_keyframe_stands_ten_seconds_under_default_pd():
    spec = g1_spec()
    add_ground_plane(spec)
    attach_pd_servos(spec)
    model = spec.compile()
    assert model.opt.timestep == pytest.approx(0.001)  # physics and PD at 1 kHz
    data = mujoco.MjData(model)
    mujoco.mj_resetDataKeyframe(model, data, model.key("stand").id)
    z0 = data.qpos[2]
    heights = []
    for _ in range(100):
        mujoco.mj_step(model, data, nstep=100)
        heights.append(data.qpos[2])
    assert data.time == pytest.approx(10.0)
    assert z0 - min(heights) < 0.03


def test_mjcf_element_view_composes():
    root = g1_mjcf()
    assert root.find("joint", "left_knee_joint") is not None
    assert root.find("camera", EGO_CAMERA) is not None

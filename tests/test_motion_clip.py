"""MotionClip: real-data loading, resampling, velocities, windows, editing, file round trips, bad input."""

import pickle

import numpy as np
import pytest
import torch

from physiflow.motion import MotionClip, read_clips, synthesize
from physiflow.motion.clip import angular_velocity
from physiflow.robot import G1_JOINT_NAMES, load_g1_model
from physiflow.robot.conventions import axis_angle_to_quat, quat_mul
from physiflow.robot.kinematics import TorchForwardKinematics, mujoco_forward_kinematics


@pytest.fixture(scope="module")
def real_clip(g1_moves_dir):
    return MotionClip.from_csv(g1_moves_dir / "bonus" / "B_HandsUp.csv", fps=60)


@pytest.fixture(scope="module")
def walk():
    return synthesize("locomotion", seed=3).clip


def test_real_clips_load_with_unit_quaternions_and_names(g1_moves_dir):
    clips = read_clips(g1_moves_dir / "bonus", fps=60)
    assert [c.name for c in clips] == ["B_Fence1", "B_Fence2", "B_HandsUp"]
    for clip in clips:
        assert clip.fps == 60 and clip.joint_pos.shape == (clip.num_frames, 29)
        np.testing.assert_allclose(np.linalg.norm(clip.root_quat, axis=1), 1.0, atol=1e-12)
        assert clip.root_quat[0, 0] > 0.5  # xyzw in the file became wxyz: w is the 4th CSV column


def test_resample_60_to_50_preserves_pose_at_shared_instants(real_clip):
    resampled = real_clip.resample(50)
    assert resampled.fps == 50
    assert resampled.duration == pytest.approx(real_clip.duration, abs=1 / 50)
    shared_60 = np.arange(0, real_clip.num_frames, 6)  # every 0.1 s
    shared_50 = shared_60 // 6 * 5
    keep = shared_50 < resampled.num_frames
    error = np.linalg.norm(real_clip.body_pos[shared_60[keep]] - resampled.body_pos[shared_50[keep]], axis=-1)
    assert error.max() < 1e-3
    # between shared instants the pose is interpolated, not held: it lies between its neighbours
    assert not np.allclose(resampled.joint_pos[1], real_clip.joint_pos[1])


def _rotation_prediction_errors(clip):
    """Angle (rad) from frame t rotated by the mean angular velocity over dt to frame t + 1, and from frame t."""
    q = torch.tensor(clip.root_quat)
    omega = torch.tensor((clip.root_ang_vel[1:] + clip.root_ang_vel[:-1]) / 2)

    def angle_to_next(pred):
        return 2 * torch.arccos((pred * q[1:]).sum(-1).abs().clamp(max=1.0))

    return angle_to_next(quat_mul(axis_angle_to_quat(omega * clip.dt), q[:-1])), angle_to_next(q[:-1])


def test_angular_velocity_predicts_the_next_orientation():
    clip = synthesize("turn_around", seed=0).clip
    error, still = _rotation_prediction_errors(clip)
    assert error.max() < 1e-3
    assert error.sum() < 0.05 * still.sum()


def test_velocities_are_consistent_with_positions(real_clip):
    dt = real_clip.dt
    # joint and root positions: trapezoidal integration of the velocities reproduces the trajectory
    integrated = real_clip.joint_pos[0] + np.cumsum((real_clip.joint_vel[1:] + real_clip.joint_vel[:-1]) / 2 * dt, 0)
    assert np.abs(integrated - real_clip.joint_pos[1:]).max() < 0.05
    root = real_clip.root_pos[0] + np.cumsum((real_clip.root_lin_vel[1:] + real_clip.root_lin_vel[:-1]) / 2 * dt, 0)
    assert np.abs(root - real_clip.root_pos[1:]).max() < 0.02
    # angular velocity: rotating frame t by omega * dt lands on frame t + 1
    error, still = _rotation_prediction_errors(real_clip)  # mocap jitter: looser than on smooth motion
    assert error.max() < 5e-3
    assert error.sum() < 0.3 * still.sum()
    assert real_clip.body_lin_vel.shape == (real_clip.num_frames, 30, 3)
    np.testing.assert_allclose(real_clip.body_lin_vel[:, 0], real_clip.root_lin_vel, atol=1e-9)
    np.testing.assert_allclose(real_clip.body_ang_vel[:, 0], real_clip.root_ang_vel, atol=1e-9)


def test_angular_velocity_of_a_constant_spin():
    t = np.arange(50) / 50
    yaw = 1.3 * t
    quat = np.stack([np.cos(yaw / 2), 0 * t, 0 * t, np.sin(yaw / 2)], axis=1)
    np.testing.assert_allclose(angular_velocity(quat, 1 / 50), np.tile([0, 0, 1.3], (50, 1)), atol=1e-9)


def test_state_and_heading_frame_windows_are_invariant_to_where_the_clip_is(walk):
    moved = walk.aligned_to(np.array([3.0, -2.0]), yaw=2.5)
    assert walk.state.shape == (walk.num_frames, 38)
    a, valid_a = walk.future_windows(10, frame="heading")
    b, valid_b = moved.future_windows(10, frame="heading")
    np.testing.assert_allclose(a, b, atol=1e-9)
    np.testing.assert_array_equal(valid_a, valid_b)
    world, _ = walk.future_windows(10, frame="world")
    np.testing.assert_allclose(world[0, 0], walk.state[1])
    np.testing.assert_allclose(walk.body_pos_heading, moved.body_pos_heading, atol=1e-9)
    # the last frame has no future: every entry invalid and zero, never padded with copies
    assert not valid_a[-1].any() and np.all(a[-1] == 0)
    assert valid_a[-11].all() and not valid_a[-10, -1]
    inc, valid_inc = walk.future_windows(10, frame="heading", increments=True)
    np.testing.assert_allclose(np.cumsum(inc[0], 0)[-1] + walk.future_windows(1)[0][0, 0] - inc[0, 0], a[0, -1],
                               atol=1e-9)
    assert valid_inc.shape == (walk.num_frames, 10)


def test_slice_concatenate_and_blend(walk):
    first, second = walk.slice(0, 100), walk.slice(100)
    joined = first.concatenate(second)
    np.testing.assert_array_equal(joined.qpos, walk.qpos)
    turn = synthesize("turn_left", seed=0).clip
    blended = walk.blend(turn, 20)
    assert blended.num_frames == walk.num_frames + turn.num_frames - 20
    np.testing.assert_allclose(blended.qpos[: walk.num_frames - 20], walk.qpos[: walk.num_frames - 20])
    # after the transition the second clip continues from where the first one stood
    assert np.linalg.norm(blended.root_pos[-1, :2] - walk.root_pos[-21, :2]) < 0.5
    jump = np.abs(np.diff(blended.joint_pos, axis=0)).max()
    assert jump < 0.1
    with pytest.raises(ValueError, match="resample first"):
        walk.concatenate(walk.resample(25))


def test_torch_fk_matches_mujoco(real_clip):
    model = load_g1_model()
    fk = TorchForwardKinematics(model)
    qpos = real_clip.qpos[::20]
    pos, quat = mujoco_forward_kinematics(model, qpos)
    q = torch.tensor(qpos)
    tpos, tquat = fk(q[:, :3], q[:, 3:7], q[:, 7:])
    np.testing.assert_allclose(tpos.numpy(), pos, atol=1e-9)
    dot = np.abs((tquat.numpy() * quat).sum(-1))
    np.testing.assert_allclose(dot, 1.0, atol=1e-9)
    # differentiable: gradients reach the joint angles
    joints = q[:, 7:].clone().requires_grad_(True)
    fk(q[:, :3], q[:, 3:7], joints)[0].sum().backward()
    assert joints.grad.abs().sum() > 0


@pytest.mark.parametrize("fmt", ["csv", "npz", "pkl"])
def test_file_round_trips(walk, tmp_path, fmt):
    path = getattr(walk, f"to_{fmt}")(tmp_path / f"walk.{fmt}")
    loaded = MotionClip.from_csv(path, fps=walk.fps) if fmt == "csv" else getattr(MotionClip, f"from_{fmt}")(path)
    assert loaded.fps == walk.fps and loaded.name == "walk"
    np.testing.assert_allclose(loaded.qpos, walk.qpos, atol=1e-8)


def test_real_csv_round_trip(real_clip, tmp_path):
    loaded = MotionClip.from_csv(real_clip.to_csv(tmp_path / "c.csv"), fps=60)
    np.testing.assert_allclose(loaded.qpos, real_clip.qpos, atol=1e-8)


def _write_rows(path, rows):
    path.write_text("\n".join(",".join(f"{v}" for v in row) for row in rows))
    return path


def _row():
    return [0.0, 0.0, 0.79, 0.0, 0.0, 0.0, 1.0] + [0.1] * 29


def test_bad_csv_input_names_file_and_row(tmp_path):
    with pytest.raises(ValueError, match=r"short\.csv: line 2 has 35 columns, expected 36"):
        MotionClip.from_csv(_write_rows(tmp_path / "short.csv", [_row(), _row()[:-1]]), fps=60)
    nan = _row()
    nan[10] = float("nan")
    with pytest.raises(ValueError, match=r"nan\.csv: line 2, column 11 holds nan"):
        MotionClip.from_csv(_write_rows(tmp_path / "nan.csv", [_row(), nan]), fps=60)
    inf = _row()
    inf[0] = float("inf")
    with pytest.raises(ValueError, match=r"inf\.csv: line 1, column 1 holds inf"):
        MotionClip.from_csv(_write_rows(tmp_path / "inf.csv", [inf]), fps=60)
    quat = _row()
    quat[6] = 0.5
    with pytest.raises(ValueError, match=r"quat\.csv: line 3: the quaternion in columns 4-7 \(xyzw\) has norm 0\.5000"):
        MotionClip.from_csv(_write_rows(tmp_path / "quat.csv", [_row(), _row(), quat]), fps=60)
    near = _row()
    near[6] = 1.004  # within tolerance: normalised, not rejected
    clip = MotionClip.from_csv(_write_rows(tmp_path / "near.csv", [near]), fps=60)
    assert np.linalg.norm(clip.root_quat[0]) == pytest.approx(1.0)
    for fps in (0, -5, float("nan"), None):
        with pytest.raises(ValueError, match=r"fps\.csv: fps must be a positive"):
            MotionClip.from_csv(_write_rows(tmp_path / "fps.csv", [_row()]), fps=fps)
    with pytest.raises(ValueError, match=r"text\.csv: line 1 has a value that is not a number"):
        (tmp_path / "text.csv").write_text(",".join(["x"] * 36))
        MotionClip.from_csv(tmp_path / "text.csv", fps=60)


def test_bad_npz_input_names_key(tmp_path, walk):
    qpos = walk.qpos
    np.savez(tmp_path / "nofps.npz", joint_pos=qpos)
    with pytest.raises(ValueError, match=r"nofps\.npz: missing key 'fps'"):
        MotionClip.from_npz(tmp_path / "nofps.npz")
    names = list(G1_JOINT_NAMES)
    names[4] = "left_toe_joint"
    np.savez(tmp_path / "names.npz", fps=50, joint_pos=qpos, joint_names=np.array(names))
    with pytest.raises(ValueError, match=r"names\.npz: unknown joint names \['left_toe_joint'\]"):
        MotionClip.from_npz(tmp_path / "names.npz")
    swapped = list(G1_JOINT_NAMES)
    swapped[0], swapped[1] = swapped[1], swapped[0]
    np.savez(tmp_path / "order.npz", fps=50, joint_pos=qpos, joint_names=np.array(swapped))
    with pytest.raises(ValueError, match=r"order\.npz: key 'joint_names' is not in physiflow's G1 joint order"):
        MotionClip.from_npz(tmp_path / "order.npz")
    np.savez(tmp_path / "shape.npz", fps=50, joint_pos=qpos[:, :30])
    with pytest.raises(ValueError, match=r"shape\.npz: key 'joint_pos' must have shape \[T, 36\]"):
        MotionClip.from_npz(tmp_path / "shape.npz")
    np.savez(tmp_path / "zero.npz", fps=0, joint_pos=qpos)
    with pytest.raises(ValueError, match=r"zero\.npz: key 'fps': fps must be a positive"):
        MotionClip.from_npz(tmp_path / "zero.npz")


class _Exploit:
    def __reduce__(self):
        import os

        return (os.system, ("echo pwned",))


def test_pickles_are_restricted(tmp_path):
    (tmp_path / "evil.pkl").write_bytes(pickle.dumps({"fps": 30, "root_pos": _Exploit()}))
    with pytest.raises(ValueError, match=r"evil\.pkl: refusing to load (posix|os)\.system"):
        MotionClip.from_pkl(tmp_path / "evil.pkl")
    (tmp_path / "list.pkl").write_bytes(pickle.dumps([1, 2]))
    with pytest.raises(ValueError, match=r"list\.pkl: expected a dict"):
        MotionClip.from_pkl(tmp_path / "list.pkl")
    (tmp_path / "missing.pkl").write_bytes(pickle.dumps({"fps": 30, "root_pos": np.zeros((2, 3))}))
    with pytest.raises(ValueError, match=r"missing\.pkl: missing key 'root_rot'"):
        MotionClip.from_pkl(tmp_path / "missing.pkl")


def test_in_memory_validation():
    with pytest.raises(ValueError, match="different lengths"):
        MotionClip(50, np.zeros((3, 3)), np.tile([1.0, 0, 0, 0], (2, 1)), np.zeros((3, 29)))
    with pytest.raises(ValueError, match=r"joint_pos must have shape \[T, 29\]"):
        MotionClip(50, np.zeros((3, 3)), np.tile([1.0, 0, 0, 0], (3, 1)), np.zeros((3, 28)))
    clip = MotionClip(50, np.zeros((3, 3)), np.tile([1.0, 0, 0, 0], (3, 1)), np.zeros((3, 29)))
    with pytest.raises(ValueError, match=r"sample times must lie in \[0, 0\.0400\]"):
        clip.sample(np.array([0.05]))
    with pytest.raises(ValueError):
        clip.root_pos[0, 0] = 1.0  # read-only arrays: derived caches cannot go stale


def test_grounded_puts_the_lowest_sole_on_the_floor(real_clip):
    grounded = real_clip.grounded()
    assert grounded.sole_points[..., 2].min() == pytest.approx(0.0, abs=1e-9)
    np.testing.assert_allclose(grounded.joint_pos, real_clip.joint_pos)


def test_grounding_by_window_keeps_a_drifting_clip_on_the_floor():
    from physiflow.motion import synthesize

    clip = synthesize("locomotion", seed=0).clip
    t = np.arange(clip.num_frames) / clip.fps
    drift = 0.02 + 0.015 * np.sin(2 * np.pi * t / 4.0)  # floats 0.5 to 3.5 cm, slowly
    floating = MotionClip(clip.fps, clip.root_pos + np.stack([0 * t, 0 * t, drift], axis=1), clip.root_quat,
                          clip.joint_pos)
    once, windowed = floating.grounded(), floating.grounded(window_seconds=0.5)
    assert once.sole_points[..., 2].min() == pytest.approx(0.0, abs=1e-9)
    per_second = [slice(i, i + round(clip.fps)) for i in range(0, clip.num_frames - round(clip.fps), round(clip.fps))]
    lowest_once = [once.sole_points[s][..., 2].min() for s in per_second]
    lowest_windowed = [windowed.sole_points[s][..., 2].min() for s in per_second]
    assert max(lowest_once) > 0.01  # one shift leaves much of the clip in the air
    assert max(np.abs(lowest_windowed)) < 0.004  # the windowed shift grounds every second of it
    with pytest.raises(ValueError, match="window_seconds must be positive"):
        floating.grounded(window_seconds=0)


def test_unreadable_files_are_refused_by_name(tmp_path):
    from physiflow.envs import make_dm_env

    (tmp_path / "binary.csv").write_bytes(bytes(range(256)) * 4)
    with pytest.raises(ValueError, match=r"binary\.csv: not a text CSV file"):
        MotionClip.from_csv(tmp_path / "binary.csv", fps=60)
    (tmp_path / "empty.pkl").write_bytes(b"")
    with pytest.raises(ValueError, match=r"empty\.pkl: not a readable pickle"):
        MotionClip.from_pkl(tmp_path / "empty.pkl")
    (tmp_path / "broken.npz").write_bytes(b"PK\x03\x04 not really a zip")
    with pytest.raises(ValueError, match=r"broken\.npz: not a readable NPZ archive"):
        MotionClip.from_npz(tmp_path / "broken.npz")
    with pytest.raises(ValueError, match=r"motions must be MotionClips or a MotionLibrary, got the path 'walk\.csv'"):
        make_dm_env("tracking", motions="walk.csv")


def test_a_mirrored_clip_mirrored_again_is_the_same_and_left_turns_become_right_turns():
    import numpy as np

    from physiflow.motion import synthesize
    from physiflow.robot.g1 import G1_BODY_NAMES

    clip = synthesize("turn_left", seed=0).clip
    mirror = clip.mirrored()
    again = mirror.mirrored()
    for field in ("root_pos", "root_quat", "joint_pos"):
        assert np.array_equal(getattr(again, field), getattr(clip, field)), field
    assert again.name == clip.name and mirror.name == clip.name + "_mirrored"
    turn = clip.heading[-1] - clip.heading[0]
    assert turn > 1.0 and mirror.heading[-1] - mirror.heading[0] == pytest.approx(-turn)
    left, right = G1_BODY_NAMES.index("left_wrist_yaw_link"), G1_BODY_NAMES.index("right_wrist_yaw_link")
    assert np.allclose(mirror.body_pos[:, left] * [1, -1, 1], clip.body_pos[:, right], atol=1e-4)
    seated = synthesize("navigate_sit", seed=0).clip
    assert seated.mirrored().seat.y == pytest.approx(-seated.seat.y)

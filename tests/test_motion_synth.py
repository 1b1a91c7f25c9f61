"""The task-motion synthesizer: every task over many seeds passes the plausibility checks."""

import numpy as np
import pytest

from physiflow.motion import TASKS, MotionClip, check_motion, evaluate_task, synthesize
from physiflow.motion.kinematics import PELVIS_SEAT_OFFSET, center_of_mass
from physiflow.motion.quality import QualityLimits
from physiflow.motion.synth.builder import SEAT_TRANSFER_BACK, MotionBuilder
from physiflow.robot.g1 import G1_BODY_NAMES

SEEDS = range(6)


@pytest.mark.parametrize("task", TASKS)
def test_every_task_is_plausible_and_achieves_its_metadata(task):
    instructions = set()
    for seed in SEEDS:
        motion = synthesize(task, seed=seed)
        assert motion.clip.fps == 50
        assert motion.metadata["task"] == task and motion.metadata["seed"] == seed
        report = check_motion(motion.clip, motion.metadata)
        assert report.passed, (seed, report.failures)
        assert report.max_penetration_m <= 0.01 and report.max_stance_slide_m <= 0.02
        instructions.add(motion.instruction)
    assert len(instructions) >= 2  # several phrasings, chosen by the seed


@pytest.mark.slow
@pytest.mark.parametrize("task", TASKS)
def test_every_task_over_fifty_seeds(task):
    failures = {seed: check_motion(m.clip, m.metadata).failures
                for seed in range(50) for m in [synthesize(task, seed=seed)]}
    assert not {s: f for s, f in failures.items() if f}


def test_synthesis_is_deterministic_and_seeds_differ():
    a, b = synthesize("navigation_short", seed=7), synthesize("navigation_short", seed=7)
    np.testing.assert_array_equal(a.clip.qpos, b.clip.qpos)
    assert a.instruction == b.instruction and a.metadata == b.metadata
    c = synthesize("navigation_short", seed=8)
    assert c.metadata["item_position"] != a.metadata["item_position"]


def test_parameters_can_be_fixed_and_unknown_ones_are_refused():
    motion = synthesize("turn_left", seed=0, turn_angle=np.pi / 2, step_length=0.2)
    assert motion.metadata["turn_angle"] == pytest.approx(np.pi / 2)
    assert evaluate_task("turn_left", motion.clip, motion.metadata)["turn_error_deg"] < 10
    sit = synthesize("navigate_sit", seed=0, seat_height=0.36, color="red")
    assert sit.metadata["seat_height"] == 0.36 and "red" in sit.instruction
    with pytest.raises(ValueError, match=r"unknown parameters for task 'locomotion': \['wings'\]"):
        synthesize("locomotion", seed=0, wings=2)
    with pytest.raises(ValueError, match="unknown task 'fly'"):
        synthesize("fly", seed=0)


def test_checks_catch_implausible_motion():
    good = synthesize("locomotion", seed=0).clip
    sunk = MotionClip(good.fps, good.root_pos - [0, 0, 0.05], good.root_quat, good.joint_pos)
    assert any("ground penetration" in f for f in check_motion(sunk).failures)
    joints = good.joint_pos.copy()
    joints[100, 3] = 3.5  # knee beyond its range, and a jerk spike
    bad = MotionClip(good.fps, good.root_pos, good.root_quat, joints)
    failures = " ".join(check_motion(bad).failures)
    assert "joint limits" in failures and "jerk max" in failures
    slid = good.root_pos.copy()
    slid[:, 0] += np.linspace(0, 0.5, good.num_frames)  # the whole body drifts: stance feet slide
    drifting = MotionClip(good.fps, slid, good.root_quat, good.joint_pos)
    assert any("sliding" in f for f in check_motion(drifting).failures)
    meta = dict(synthesize("turn_around", seed=0).metadata)
    assert any("not achieved" in f for f in check_motion(synthesize("turn_left", seed=0).clip, meta).failures)
    assert QualityLimits().penetration_m == 0.01


def test_task_goals_in_the_world_and_seen_from_the_robot():
    from physiflow.motion.tasks import goal_in_heading_frame, task_goal

    nav = synthesize("navigation_short", seed=3)
    goal = task_goal("navigation_short", nav.metadata)
    np.testing.assert_allclose(goal, nav.metadata["target_position"])
    assert task_goal("raise_arm", synthesize("raise_arm", seed=0).metadata) is None
    np.testing.assert_allclose(task_goal("turn_left", {"turn_angle": np.pi / 2}), [0.0, 1.0], atol=1e-12)
    clip = nav.clip
    seen = goal_in_heading_frame(goal, clip.root_pos, clip.heading)
    assert np.linalg.norm(seen[-1]) < 0.05  # the motion ends on its target
    # a robot at (1, 1) facing +y sees the point (1, 3) 2 m straight ahead
    np.testing.assert_allclose(goal_in_heading_frame(np.array([1.0, 3.0]), np.array([[1.0, 1.0, 0.7]]),
                                                     np.array([np.pi / 2])), [[2.0, 0.0]], atol=1e-12)


def test_task_oracle_holds_the_task_goal_side_and_chair_facing():
    from physiflow.motion.tasks import NUM_TASKS, ORACLE_DIM, task_oracle

    # a robot at (1, 1) facing +y: the target (1, 3) is 2 m ahead
    nav = task_oracle("navigation_short", {"target_position": [1.0, 3.0]}, np.array([[1.0, 1.0]]),
                      np.array([np.pi / 2]))
    expected = np.zeros((1, ORACLE_DIM))
    expected[0, 1], expected[0, NUM_TASKS : NUM_TASKS + 3] = 1.0, [2.0, 0.0, 1.0]
    np.testing.assert_allclose(nav, expected, atol=1e-12)
    # the goal placed 1 m further along +y (ahead) and 0.5 m along -x (to the robot's left)
    off = task_oracle("navigation_short", {"target_position": [1.0, 3.0]}, np.array([[1.0, 1.0]]),
                      np.array([np.pi / 2]), goal_offset=np.array([-0.5, 1.0]))
    np.testing.assert_allclose(off[0, NUM_TASKS : NUM_TASKS + 2], [3.0, 0.5], atol=1e-12)
    arm = task_oracle("raise_arm", {"side": "right"}, np.zeros((2, 2)), np.zeros(2))
    assert (arm[:, 8] == 1).all() and (arm[:, NUM_TASKS : NUM_TASKS + 3] == 0).all()
    assert (arm[:, NUM_TASKS + 3] == -1).all()
    circle = task_oracle("navigate_circle", {"item_position": [2.0, 0.0], "direction": -1}, np.zeros((1, 2)),
                         np.zeros(1))
    assert circle[0, NUM_TASKS + 3] == -1 and circle[0, NUM_TASKS] == 2.0
    # a chair facing +x seen by a robot facing +y lies a quarter turn to its right
    sit = task_oracle("navigate_sit", {"seat_position": [0.0, 1.0], "chair_yaw": 0.0}, np.zeros((1, 2)),
                      np.array([np.pi / 2]))
    np.testing.assert_allclose(sit[0, NUM_TASKS + 4 :], [0.0, -1.0], atol=1e-12)
    np.testing.assert_allclose(sit[0, NUM_TASKS : NUM_TASKS + 2], [1.0, 0.0], atol=1e-12)


def test_predicates_judge_what_the_instruction_names():
    """"turn left" and "walk forward" name no angle or distance: any turn or walk in the task's range succeeds;
    "turn around" succeeds either way round."""
    from physiflow.motion.tasks import TURN_LEFT_RANGE_DEG

    for degrees, ok in ((TURN_LEFT_RANGE_DEG[0], True), (TURN_LEFT_RANGE_DEG[1] + 9, True), (135.0, False),
                        (40.0, False)):
        motion = synthesize("turn_left", seed=0, turn_angle=np.radians(degrees))
        other = synthesize("turn_left", seed=1, turn_angle=np.radians(90.0))  # judged against another draw
        assert evaluate_task("turn_left", motion.clip, other.metadata)["success"] == ok
    right_way = synthesize("turn_around", seed=0, turn_angle=-np.pi)
    assert evaluate_task("turn_around", right_way.clip, {"turn_angle": np.pi})["success"]
    short = synthesize("locomotion", seed=0, distance=1.6)
    result = evaluate_task("locomotion", short.clip, synthesize("locomotion", seed=2, distance=3.9).metadata)
    assert result["success"] and result["travelled_m"] == pytest.approx(1.6, abs=0.3)
    stay = synthesize("turn_left", seed=0, turn_angle=0.0)
    assert not evaluate_task("locomotion", stay.clip, short.metadata)["success"]


def test_the_task_registry_is_one_record_per_task_and_a_new_task_is_one_record_plus_its_synthesizer(monkeypatch):
    from physiflow.envs.scene_layout import SEAT_BODY, sample_layout
    from physiflow.motion import NUM_TASKS, TASK_SPECS, TaskSpec, task_id
    from physiflow.motion.synth import SYNTHESIZERS, synthesizer
    from physiflow.motion.synth.builder import MotionBuilder

    assert set(SYNTHESIZERS) == set(TASK_SPECS) and [task_id(t) for t in TASKS] == list(range(NUM_TASKS))
    for name, spec in TASK_SPECS.items():  # the props a record names are in its scene
        motion = synthesize(name, seed=1)
        layout = sample_layout(np.random.RandomState(0), motion.metadata, motion.clip.root_pos[:, :2])
        if spec.seated:  # the chair stands at the seat (it may be a distractor elsewhere otherwise)
            np.testing.assert_allclose(layout.bodies[SEAT_BODY][0][:2], motion.metadata["seat_position"], atol=0.5)
        if "item" in spec.props:
            np.testing.assert_allclose(layout.bodies[f"item_{motion.metadata['item']}"][0][:2],
                                       motion.metadata["item_position"])
    with pytest.raises(ValueError, match="unknown props"):
        TaskSpec("wave", 9, "Wave", ("wave",), lambda clip, meta: {"success": True}, props=("flag",))

    def stood_still(clip, meta):
        moved = float(np.linalg.norm(clip.root_pos[-1, :2] - clip.root_pos[0, :2]))
        return {"moved_m": moved, "success": moved < 0.05}

    monkeypatch.setitem(TASK_SPECS, "stand_still", TaskSpec("stand_still", 9, "Stand still", ("stay where you are",),
                                                            stood_still))
    monkeypatch.setattr("physiflow.motion.synth.SYNTHESIZERS", dict(SYNTHESIZERS))
    synthesizer("stand_still")(lambda rng, p: (MotionBuilder(rng=rng).idle(1.0), {}))
    motion = synthesize("stand_still", seed=0)
    assert motion.instruction == "stay where you are" and evaluate_task("stand_still", motion.clip, motion.metadata)[
        "success"]
    with pytest.raises(ValueError, match="already has a synthesizer"):
        synthesizer("stand_still")(lambda rng, p: None)


@pytest.mark.parametrize("task", ["navigation_short", "navigate_sit", "navigate_circle"])  # its three paths
def test_path_wander_starts_walks_off_straight_ahead_and_still_reaches_the_goal(task):
    """``path_wander_deg`` bends the walk's start within the spread (0 reproduces the default motion exactly);
    the motion stays plausible and its task's predicate still passes; every task accepts it."""
    import math

    np.testing.assert_array_equal(synthesize(task, seed=3, path_wander_deg=0.0).clip.qpos,
                                  synthesize(task, seed=3).clip.qpos)
    bearings = []
    for seed in SEEDS[:3]:
        motion = synthesize(task, seed=seed, path_wander_deg=40.0)
        assert check_motion(motion.clip, motion.metadata).passed, seed
        assert evaluate_task(task, motion.clip, motion.metadata)["success"], seed
        xy = motion.clip.root_pos[:, :2]
        step = xy[np.argmax(np.linalg.norm(xy - xy[0], axis=1) > 0.3)] - xy[0]  # 0.3 m into the walk
        bearings.append(math.degrees(math.atan2(step[1], step[0])))
    assert max(abs(b) for b in bearings) <= 45.0
    assert np.std(bearings) > 5.0  # the starts spread
    synthesize("raise_arm", seed=0, path_wander_deg=40.0)  # no path: accepted, nothing to bend
    for bad in (-1.0, 90.0):
        with pytest.raises(ValueError, match="path_wander_deg"):
            synthesize(task, seed=0, path_wander_deg=bad)


def test_circle_wobble_swells_and_shrinks_the_loop_and_still_goes_round():
    """``circle_wobble`` varies the loop's radius within that fraction of it, back to the radius at the loop's end
    (0 reproduces the default motion exactly); the item is then off square to the side while the loop goes on,
    the motion stays plausible and the predicate passes; every task accepts it, out of range it is refused."""
    import math

    np.testing.assert_array_equal(synthesize("navigate_circle", seed=3, circle_wobble=0.0).clip.qpos,
                                  synthesize("navigate_circle", seed=3).clip.qpos)
    spreads = []
    for seed in SEEDS[:3]:
        motion = synthesize("navigate_circle", seed=seed, circle_wobble=0.25)
        assert check_motion(motion.clip, motion.metadata).passed, seed
        assert evaluate_task("navigate_circle", motion.clip, motion.metadata)["success"], seed
        rel = motion.clip.root_pos[:, :2] - np.asarray(motion.metadata["item_position"])
        radius, nominal = np.linalg.norm(rel, axis=1), motion.metadata["radius"]
        swept = np.abs(np.unwrap(np.arctan2(rel[:, 1], rel[:, 0])))
        swept = np.abs(swept - swept[np.argmin(np.abs(radius - nominal))])  # from where the approach meets the loop
        on_loop = (swept > math.radians(10)) & (swept < math.radians(350))
        assert 0.75 * nominal - 0.05 <= radius[on_loop].min() and radius[on_loop].max() <= 1.25 * nominal + 0.05
        # the item's bearing from the robot's heading while on the loop: square to the side without the wobble
        bearing = np.degrees(np.arctan2(-rel[:, 1], -rel[:, 0]) - motion.clip.heading)
        spreads.append(np.ptp((bearing[on_loop] + 180) % 360 - 180))
    assert max(spreads) > 20.0
    synthesize("turn_left", seed=0, circle_wobble=0.2)  # no loop: accepted, nothing to wobble
    for bad in (-0.1, 0.5):
        with pytest.raises(ValueError, match="circle_wobble"):
            synthesize("navigate_circle", seed=0, circle_wobble=bad)
    assert math.isclose(synthesize("navigate_circle", seed=3).metadata["radius"],
                        synthesize("navigate_circle", seed=3, circle_wobble=0.25).metadata["radius"])


def test_loop_overshoot_goes_on_past_the_loops_start_by_that_share_of_a_turn():
    """``loop_overshoot`` sweeps that much more of a turn around the item, from the start and when resumed (0
    reproduces the default motion exactly); every task accepts it, out of range it is refused."""
    np.testing.assert_array_equal(synthesize("navigate_circle", seed=3, loop_overshoot=0.0).clip.qpos,
                                  synthesize("navigate_circle", seed=3).clip.qpos)
    for resume in (False, True):
        plain = synthesize("navigate_circle", seed=3, resume=resume)
        longer = synthesize("navigate_circle", seed=3, resume=resume, loop_overshoot=0.2)
        assert check_motion(longer.clip, longer.metadata).passed
        extra = (evaluate_task("navigate_circle", longer.clip, longer.metadata)["swept_deg"]
                 - evaluate_task("navigate_circle", plain.clip, plain.metadata)["swept_deg"])
        assert abs(extra - 0.2 * 360.0) < 10.0, (resume, extra)
        assert longer.clip.duration > plain.clip.duration
    synthesize("raise_arm", seed=0, loop_overshoot=0.2)  # no loop: accepted, nothing to go on with
    for bad in (-0.1, 0.5):
        with pytest.raises(ValueError, match="loop_overshoot"):
            synthesize("navigate_circle", seed=0, loop_overshoot=bad)


@pytest.mark.parametrize("task", ["turn_around", "navigate_sit"])
def test_turn_pause_stops_a_turn_part_of_the_way_round_and_it_goes_on_to_the_same_heading(task):
    """``turn_pause`` stands the robot still for half to all of that many seconds part of the way through a turn
    on the spot, and the turn then ends where it would have; the motion stays plausible and the predicate passes
    (0 reproduces the default motion exactly); below 0 it is refused."""
    np.testing.assert_array_equal(synthesize(task, seed=2, turn_pause=0.0).clip.qpos,
                                  synthesize(task, seed=2).clip.qpos)
    plain, paused = synthesize(task, seed=2), synthesize(task, seed=2, turn_pause=1.5)
    assert check_motion(paused.clip, paused.metadata).passed
    assert evaluate_task(task, paused.clip, paused.metadata)["success"]
    assert abs(float(np.unwrap(paused.clip.heading)[-1] - np.unwrap(plain.clip.heading)[-1])) < 1e-6
    turning = np.abs(np.diff(np.unwrap(paused.clip.heading))) * 50.0  # rad/s
    still = np.abs(np.diff(paused.clip.qpos, axis=0)).max(axis=1) < 1e-9
    heading = np.unwrap(paused.clip.heading)
    turned_before = np.abs(heading - heading[0])
    # the robot stands still somewhere strictly inside a turn: part of it done, part of it to come
    inside = still & (turned_before[1:] > 0.2) & (np.abs(heading[-1] - heading[1:]) > 0.2) & (turning < 1e-6)
    runs = np.diff(np.flatnonzero(np.diff(np.concatenate([[0], inside.astype(int), [0]]))))[::2]
    assert runs.max() >= 0.75 * 50 and runs.max() <= 1.5 * 50 + 1
    assert paused.clip.duration > plain.clip.duration
    with pytest.raises(ValueError, match="turn_pause must be >= 0"):
        synthesize(task, seed=2, turn_pause=-0.5)


@pytest.mark.parametrize("task", ["navigate_sit", "navigate_circle"])
def test_approach_miss_ends_the_walk_off_its_spot_and_a_shuffle_corrects_it(task):
    """``approach_miss_m`` ends the walk within that distance of its spot, off it, and short steps keeping the
    heading bring the robot onto it (0 reproduces the default motion exactly); the motion stays plausible and the
    predicate passes; every task accepts it, out of range it is refused."""
    from physiflow.motion.synth import plan_motion

    np.testing.assert_array_equal(synthesize(task, seed=3, approach_miss_m=0.0).clip.qpos,
                                  synthesize(task, seed=3).clip.qpos)
    for seed in SEEDS[:3]:
        motion = synthesize(task, seed=seed, approach_miss_m=0.3)
        assert check_motion(motion.clip, motion.metadata).passed, seed
        assert evaluate_task(task, motion.clip, motion.metadata)["success"], seed
        assert motion.clip.num_frames > synthesize(task, seed=seed).clip.num_frames  # the shuffle takes time
    builder = plan_motion("raise_arm", seed=0).builder  # a shuffle keeps the heading, whichever way it goes
    start = builder.center.copy()
    builder.step_to(start[:2] + np.array([-0.1, 0.15]))
    np.testing.assert_allclose(builder.center, [start[0] - 0.1, start[1] + 0.15, start[2]], atol=1e-9)
    synthesize("turn_left", seed=0, approach_miss_m=0.2)  # nothing to walk to: accepted
    for bad in (-0.1, 0.5):
        with pytest.raises(ValueError, match="approach_miss_m"):
            synthesize(task, seed=0, approach_miss_m=bad)


@pytest.mark.parametrize("seat_height", [0.3, 0.4])
def test_sitting_down_and_standing_up_keep_the_centre_of_mass_over_the_feet_off_the_seat(seat_height):
    """A pelvis off the seat is carried by the feet alone: its centre of mass has to be above the soles, 2 cm
    inside the heel, or no controller can follow the motion (quasi-static: the transfers are slow)."""
    sitting = MotionBuilder().idle(0.2).sit_down(seat_height)
    standing = MotionBuilder(seated_height=seat_height).idle(0.2).stand_up()
    for builder in (sitting, standing):
        clip, residual = builder.build()
        assert residual < 1e-3
        com = center_of_mass(clip.root_pos, clip.root_quat, clip.joint_pos)
        soles = clip.sole_points  # [T, 2, 4, 3]; the motions face +x
        off_seat = clip.root_pos[:, 2] > seat_height + PELVIS_SEAT_OFFSET + 0.01
        assert off_seat.sum() > 20
        heel, toe = soles[..., 0].min(axis=(1, 2)), soles[..., 0].max(axis=(1, 2))
        assert np.all(com[off_seat, 0] > heel[off_seat] + 0.02)
        assert np.all(com[off_seat, 0] < toe[off_seat])
    # the relaxed seated pose has the centre of mass behind the heels: rising from it straight would fall back
    seated = standing.build()[0]
    assert center_of_mass(seated.root_pos[:1], seated.root_quat[:1], seated.joint_pos[:1])[0, 0] < heel[0]


def test_the_stand_up_task_starts_seated_with_the_feet_back_and_rises_without_a_seated_step():
    """The tracker never learned to step its feet back while seated, so the task's motion starts where rising
    needs no step: the pelvis SEAT_TRANSFER_BACK behind the feet, the feet still until the robot stands."""
    motion = synthesize("stand_up", seed=0)
    clip = motion.clip
    feet = clip.body_pos[:, [G1_BODY_NAMES.index(f"{s}_ankle_roll_link") for s in ("left", "right")]]
    center = feet[0, :, :2].mean(axis=0)
    assert np.linalg.norm(clip.root_pos[0, :2] - center) == pytest.approx(SEAT_TRANSFER_BACK, abs=0.01)
    np.testing.assert_allclose(feet, np.repeat(feet[:1], clip.num_frames, 0), atol=2e-3)
    assert evaluate_task("stand_up", clip, motion.metadata)["success"]
    relaxed = MotionBuilder(seated_height=0.35).idle(0.2).stand_up().build()[0]  # the relaxed pose still steps
    assert relaxed.num_frames > MotionBuilder(seated_height=0.35, seated_back=SEAT_TRANSFER_BACK).idle(0.2) \
        .stand_up().build()[0].num_frames


def _resumed_motions(task: str):
    """The resumed motions of ``task`` over a few seeds, each checked for what every resumed motion holds: it is
    plausible, starts at the origin from a standstill; ``resume=False`` reproduces the default motion exactly."""
    np.testing.assert_array_equal(synthesize(task, seed=3, resume=False).clip.qpos,
                                  synthesize(task, seed=3).clip.qpos)
    for seed in SEEDS[:4]:
        motion = synthesize(task, seed=seed, resume=True)
        assert check_motion(motion.clip, motion.metadata).passed, seed
        np.testing.assert_allclose(motion.clip.root_pos[0, :2], 0.0, atol=0.03)  # every motion starts at the origin
        assert np.ptp(motion.clip.qpos[:15], axis=0).max() < 1e-4  # from a standstill
        yield motion


def test_a_resumed_circle_starts_still_part_of_the_way_round_and_finishes_the_loop():
    """``resume`` starts a loop standing off the loop's radius, part of the way round, and does the rest: the
    angle swept before (``progress_before``) and the angle swept by the motion add up to one loop in the loop's
    direction, and the motion ends on the radius; the oracle's progress starts where the loop was left and ends at
    one turn; the motion stays plausible; False reproduces the default motion exactly, and a task without a loop
    accepts the option."""
    import math

    from physiflow.motion.synth import RESUME_RADIUS_RANGE, RESUME_SWEPT_RANGE
    from physiflow.motion.tasks import ORACLE_PROGRESS, task_oracle

    for motion in _resumed_motions("navigate_circle"):
        meta, clip = motion.metadata, motion.clip
        rel = clip.root_pos[:, :2] - np.asarray(meta["item_position"])
        radius = np.linalg.norm(rel, axis=1)
        low, high = (meta["radius"] * (1 + f) for f in RESUME_RADIUS_RANGE)
        assert low - 0.03 <= radius[0] <= high + 0.03 and abs(radius[-1] - meta["radius"]) < 0.03
        turned_before, swept_before = meta["progress_before"]
        assert RESUME_SWEPT_RANGE[0] <= meta["direction"] * swept_before / (2 * math.pi) <= RESUME_SWEPT_RANGE[1]
        swept = np.unwrap(np.arctan2(rel[:, 1], rel[:, 0]))
        assert swept_before + (swept[-1] - swept[0]) == pytest.approx(meta["direction"] * 2 * math.pi, abs=0.05)
        progress = task_oracle("navigate_circle", meta, clip.root_pos, clip.heading, progress=True)[:, ORACLE_PROGRESS]
        assert progress[0] == pytest.approx([turned_before / math.pi, swept_before / (2 * math.pi)])
        assert progress[-1, 1] == pytest.approx(meta["direction"], abs=0.01)
    synthesize("turn_left", seed=0, resume=True)  # no loop: accepted, nothing to resume


def test_a_resumed_sit_starts_still_near_the_chair_and_sits_on_it():
    """``resume`` starts nav & sit standing near the chair, off the spot in front of it and off its heading: the
    robot steps onto the spot, turns and sits on the seat (the predicate passes); the chair lies where the layout
    put it, seen from the start, and the heading turned so far is in ``progress_before``; False reproduces the
    default motion exactly."""
    import math

    from physiflow.motion.synth import RESUME_NEAR_CHAIR_M

    for motion in _resumed_motions("navigate_sit"):
        meta, clip = motion.metadata, motion.clip
        assert evaluate_task("navigate_sit", clip, meta)["success"], meta["seed"]
        spot = np.asarray(meta["target_position"])
        assert RESUME_NEAR_CHAIR_M[0] - 0.03 <= np.linalg.norm(spot) <= RESUME_NEAR_CHAIR_M[1] + 0.03
        assert meta["progress_before"][1] == 0.0 and abs(meta["progress_before"][0]) <= math.pi
        facing = np.array([math.cos(meta["chair_yaw"]), math.sin(meta["chair_yaw"])])
        np.testing.assert_allclose(np.asarray(meta["seat_position"]) + SEAT_TRANSFER_BACK * facing, spot, atol=1e-9)

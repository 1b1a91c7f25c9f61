"""The goal pointer: views of many scenes with the named object's image position, the geometry from an image
position to a place in the room, the pointer's training, and a readout system whose walks take their goal from it."""

import dataclasses
import json
import math

import numpy as np
import pytest
import torch

from physiflow.data.pointer_views import POINTED_TASKS, PointerViews, PointerViewsConfig, generate_pointer_views
from physiflow.envs.scene_layout import EGO_FOVY_DEG, EGO_PITCH_DEG, image_coordinates, image_point_on_plane
from physiflow.modules.hierarchy import hierarchical_env, hierarchical_scene_env
from physiflow.modules.pointer import GoalPointer, GoalPointerConfig
from physiflow.modules.readout import (
    POINTER_MEMORY_DIM,
    PROGRESS_MEMORY_DIM,
    TaskReadout,
    TaskReadoutConfig,
    goal_from_place,
)
from physiflow.modules.system import PhysiFlowSystem
from physiflow.motion.synth import navigation_target, plan_motion, synthesize
from physiflow.motion.tasks import ORACLE_DIM, ORACLE_GOAL, PROGRESS_ORACLE_DIM, TASKS, task_id, task_oracle
from physiflow.trainers.pointer import evaluate_goal_pointer, pointer_loss, train_goal_pointer, view_states

SIZE = 32


@pytest.fixture(scope="module")
def views(tmp_path_factory) -> PointerViews:
    root = tmp_path_factory.mktemp("pointer") / "views"
    generate_pointer_views(root, PointerViewsConfig(scenes=4, views_per_scene=8, image_size=SIZE), progress=False)
    return PointerViews(root)


def test_a_planned_motion_is_the_synthesized_one_before_its_leg_ik():
    for task in ("navigation_long", "navigate_sit", "raise_arm"):
        planned, full = plan_motion(task, seed=5), synthesize(task, seed=5)
        assert planned.instruction == full.instruction
        assert planned.metadata == {k: v for k, v in full.metadata.items() if k != "duration"}
        path = planned.builder.pelvis_path
        assert path.shape == (full.clip.num_frames, 5)
        np.testing.assert_allclose(path[:, :2], full.clip.root_pos[:, :2], atol=1e-6)
    meta = synthesize("navigation_short", seed=2).metadata
    np.testing.assert_allclose(navigation_target(np.array(meta["item_position"]), meta["stop_distance"]),
                               meta["target_position"], atol=1e-9)


def test_a_point_at_a_known_height_is_found_again_from_its_image_position():
    rng = np.random.default_rng(0)
    cam_pos = np.array([[0.1, -0.2, 1.2]] * 50)
    pitch = math.radians(30.0)  # a camera looking along +x, pitched down: columns right, up, backward
    right, up = np.array([0.0, -1.0, 0.0]), np.array([math.sin(pitch), 0.0, math.cos(pitch)])
    back = np.cross(right, up)
    cam_mat = np.repeat(np.stack([right, up, back], axis=1)[None], 50, 0)
    points = np.column_stack([rng.uniform(1.0, 5.0, 50), rng.uniform(-2, 2, 50), np.full(50, 0.15)])
    uv = np.stack([image_coordinates(p[None], cam_pos[0], cam_mat[0], 90.0)[0][0] for p in points])
    np.testing.assert_allclose(image_point_on_plane(uv, cam_pos, cam_mat, 90.0, 0.15), points, atol=1e-9)
    # a ray that never comes down to the plane stays at the range limit, ahead
    far = image_point_on_plane(np.array([[0.0, -1.0]]), cam_pos[:1], cam_mat[:1], 90.0, 0.15)
    assert far[0, 0] > 7.0 and np.isfinite(far).all()


def test_pointer_views_label_the_named_object_and_are_written_whole(views, tmp_path):
    data = views.data
    assert len(views) == 32 and data["ego"].shape == (32, SIZE, SIZE, 3) and data["ego"].dtype == torch.uint8
    assert set(TASKS[int(t)] for t in data["task_id"]) == set(POINTED_TASKS)
    visible = data["visible"]
    assert 0 < int(visible.sum()) < 32 and torch.all(data["uv"][visible].abs() <= 1)
    assert len(views.instructions) == 32 and "the" in views.instructions[0]
    # the pointer's geometry finds the object where the label says it is, from the true image position
    located = GoalPointer(GoalPointerConfig(image_size=SIZE)).locate(data["uv"][visible], view_states(views)[visible],
                                                                     data["task_id"][visible])
    items = torch.tensor([TASKS[int(t)] != "navigate_sit" for t in data["task_id"][visible]])
    torch.testing.assert_close(located[items], data["goal"][visible][items], atol=1e-4, rtol=0)
    with pytest.raises(FileExistsError, match="already exists"):
        generate_pointer_views(views.root, PointerViewsConfig(scenes=1), progress=False)
    assert not list(views.root.parent.glob(".*partial"))
    with pytest.raises(ValueError, match="tasks"):
        PointerViewsConfig(tasks=("turn_left",))
    with pytest.raises(FileNotFoundError, match="no pointer views"):
        PointerViews(tmp_path)


def test_the_pointer_reads_an_instruction_and_a_view_and_round_trips(views, tmp_path):
    pointer = GoalPointer(GoalPointerConfig(channels=8, embed_dim=8, image_size=SIZE))
    out = pointer(views.data["ego"][:3], pointer.tokenizer(views.instructions[:3])["input_ids"])
    assert out["uv"].shape == (3, 2) and out["visible_logit"].shape == (3,)
    with pytest.raises(ValueError, match="input_ids"):
        pointer(views.data["ego"][:3], torch.zeros(2, 4, dtype=torch.long))
    loaded = GoalPointer.load(pointer.save(tmp_path / "p.safetensors"))
    pointed = loaded.point(views.data["ego"][:3], views.instructions[:3], view_states(views)[:3],
                           views.data["task_id"][:3])
    assert pointed["place"].shape == (3, 2) and pointed["visible"].dtype == torch.bool
    torch.testing.assert_close(loaded(views.data["ego"][:3], loaded.tokenizer(views.instructions[:3])["input_ids"]),
                               out)


def test_training_brings_the_pointer_onto_the_objects_of_its_views(views):
    torch.manual_seed(0)
    before = GoalPointer(GoalPointerConfig(channels=8, embed_dim=8, image_size=SIZE))
    from physiflow.trainers.pointer import PointerTrainingConfig, view_tokens

    def loss(pointer):
        with torch.no_grad():
            return float(pointer_loss(pointer, views.data["ego"], view_tokens(views), views.data["uv"],
                                      views.data["visible"], visibility_weight=0.1)["loss_pointer"])

    trained = train_goal_pointer(views, config=PointerTrainingConfig(steps=150, batch_size=16, lr=3e-3),
                                 pointer_config=GoalPointerConfig(channels=8, embed_dim=8), progress=False)
    assert trained.config.image_size == SIZE and trained.config.ego_fovy_deg == views.config.ego_fovy_deg
    assert loss(trained) < 0.5 * loss(before)
    report = evaluate_goal_pointer(trained, views)
    assert report["visible"] == int(views.data["visible"].sum())
    assert report["place_error_m"]["n"] == report["visible"] and report["place_error_m"]["median"] >= 0
    assert set(report["place_error_m_by_task"]) <= set(POINTED_TASKS) and 0 <= report["visibility_accuracy"] <= 1


def test_a_walk_takes_its_goal_short_of_the_pointed_item_and_a_circle_the_item_itself():
    item_world, start = np.array([3.0, 1.0]), np.zeros(2)
    robot, heading = np.array([[1.0, 0.5]]), np.array([0.4])  # where the robot is now, since the start
    place = torch.tensor(task_oracle("navigate_circle", {"item_position": item_world.tolist(), "radius": 0.8,
                                                         "direction": 1}, robot, heading)[:, ORACLE_GOAL])
    odometry = torch.tensor([[1.0, 0.5, 0.4, 2.0]])
    walk = goal_from_place(torch.tensor([task_id("navigation_long")]), place.float(), odometry)
    target = navigation_target(item_world - start, 0.575)
    expected = task_oracle("navigation_long", {"target_position": target.tolist()}, robot, heading)[:, ORACLE_GOAL]
    np.testing.assert_allclose(walk.numpy(), expected, atol=1e-5)
    circle = goal_from_place(torch.tensor([task_id("navigate_circle")]), place.float(), odometry)
    torch.testing.assert_close(circle, place.float())


def test_the_readout_takes_the_pointed_goal_only_for_a_walk_to_an_object_it_sees():
    readout = TaskReadout(TaskReadoutConfig(intent_dim=4, hidden_dim=8)).eval()
    with torch.no_grad():
        readout.heads.weight.zero_()
        readout.heads.bias.zero_()
        readout.heads.bias[task_id("navigate_circle")] = 5.0
    z, odometry = torch.zeros(2, 4), torch.zeros(2, 4)
    pointed = {"place": torch.tensor([[2.0, 1.0], [2.0, 1.0]]), "visible": torch.tensor([True, False])}
    features = readout.features(z, odometry, pointed)
    assert features.shape == (2, ORACLE_DIM) and torch.all(features[:, task_id("navigate_circle")] == 1)
    torch.testing.assert_close(features[0, ORACLE_GOAL], torch.tensor([2.0, 1.0]))
    torch.testing.assert_close(features[1, ORACLE_GOAL], torch.zeros(2))  # not seen: the readout's own
    with torch.no_grad():
        readout.heads.bias[task_id("navigate_circle")] = 0.0
        readout.heads.bias[task_id("turn_left")] = 5.0
    torch.testing.assert_close(readout.features(z, odometry, pointed)[:, ORACLE_GOAL], torch.zeros(2, 2))


@pytest.fixture(scope="module")
def pointer_system(make_tiny_brains) -> PhysiFlowSystem:
    from physiflow.modules.flow import MotionFlowMatcher, MotionGeneratorConfig
    from physiflow.modules.leverb import LatentVerbConfig, LatentVerbPolicy

    intent, flow, tracker = make_tiny_brains(16, odometry=True, ego_pitch_deg=EGO_PITCH_DEG, ego_fovy_deg=EGO_FOVY_DEG)
    torch.manual_seed(0)
    flow = MotionFlowMatcher(MotionGeneratorConfig(**{**flow.config.__dict__, "latent_dim": ORACLE_DIM}))
    readout = TaskReadout(TaskReadoutConfig(intent_dim=intent.config.fusion_dim + 4, hidden_dim=8,
                                            inputs=("feature", "odometry")))
    pointer = GoalPointer(GoalPointerConfig(channels=8, embed_dim=8, image_size=SIZE))
    leverb = LatentVerbPolicy(LatentVerbConfig(latent_dim=16, hidden=(8,)))
    return PhysiFlowSystem(intent=intent, tracker=tracker, flow=flow, readout=readout, pointer=pointer, leverb=leverb)


@pytest.fixture(scope="module")
def swap_planner(load_example):
    return load_example("swap_planner")


def _with_progress(system: PhysiFlowSystem, swap_planner) -> PhysiFlowSystem:
    """``system`` planning with a flow model that reads the task's progress (``examples/swap_planner.py``)."""
    from physiflow.modules.flow import MotionFlowMatcher, MotionGeneratorConfig

    flow = MotionFlowMatcher(MotionGeneratorConfig(**{**system.flow.config.__dict__,
                                                      "latent_dim": PROGRESS_ORACLE_DIM}))
    with pytest.raises(ValueError, match="progress"):  # the readout as it is writes no progress
        PhysiFlowSystem(intent=system.intent, tracker=system.tracker, flow=flow, readout=system.readout)
    return swap_planner.with_planner(system, flow)


def test_a_system_with_a_pointer_plans_with_it_and_round_trips(pointer_system, swap_planner, tmp_path):
    from physiflow.modules.hierarchy import INTENT_MEMORY

    loaded = PhysiFlowSystem.load(pointer_system.save(tmp_path / "system"))
    assert (tmp_path / "system" / "goal_pointer.safetensors").is_file() and loaded.pointer is not None
    remembering = dataclasses.replace(loaded.hierarchy, memory_dim=POINTER_MEMORY_DIM)
    for hierarchy in (loaded.hierarchy, remembering):
        policy = loaded.policy("physiflow", "kinematic", hierarchy=hierarchy)
        assert ("observation", "state") in policy.intent.in_keys
        assert (INTENT_MEMORY in policy.intent.in_keys) == (hierarchy.memory_dim > 0)
        env = hierarchical_env(hierarchical_scene_env(mode="kinematic", from_pixels=True, image_size=SIZE,
                                                      scene_task="navigation_short", seed=1).base_env, policy)
        td = env.rollout(6, policy)
        env.close()
        assert td["next", "hierarchy", "z_vl"].shape[-1] == ORACLE_DIM
    assert td["next", "hierarchy", "intent_memory"].shape[-1] == POINTER_MEMORY_DIM
    with pytest.raises(ValueError, match="keeps one of \\[0, 3\\]"):
        loaded.policy("physiflow", "kinematic", hierarchy=dataclasses.replace(loaded.hierarchy, memory_dim=2))
    progress = _with_progress(pointer_system, swap_planner)
    assert progress.hierarchy.memory_dim == PROGRESS_MEMORY_DIM
    for memory in (PROGRESS_MEMORY_DIM, PROGRESS_MEMORY_DIM + POINTER_MEMORY_DIM):
        policy = progress.policy("physiflow", "kinematic", hierarchy=dataclasses.replace(progress.hierarchy,
                                                                                          memory_dim=memory))
        env = hierarchical_env(hierarchical_scene_env(mode="kinematic", from_pixels=True, image_size=SIZE,
                                                      scene_task="navigate_circle", seed=1).base_env, policy)
        td = env.rollout(6, policy)
        env.close()
        assert td["next", "hierarchy", "z_vl"].shape[-1] == PROGRESS_ORACLE_DIM
        assert torch.all(td["next", "hierarchy", "intent_memory"][:, :, 2] == 1)  # the sweep has started
    anchored = swap_planner.with_planner(pointer_system, progress.flow, odometry="anchor")
    anchored = PhysiFlowSystem.load(anchored.save(tmp_path / "anchored"))
    assert anchored.hierarchy.odometry == "anchor"
    remembering = swap_planner.with_planner(anchored, progress.flow, pointer_memory=True)
    assert remembering.hierarchy.memory_dim == PROGRESS_MEMORY_DIM + POINTER_MEMORY_DIM
    assert swap_planner.with_planner(remembering, progress.flow).hierarchy.memory_dim == \
        PROGRESS_MEMORY_DIM + POINTER_MEMORY_DIM  # kept as the system has it
    without_pointer = PhysiFlowSystem(intent=progress.intent, tracker=progress.tracker, flow=progress.flow,
                                      readout=progress.readout, hierarchy=progress.hierarchy)
    with pytest.raises(ValueError, match="no pointer"):
        swap_planner.with_planner(without_pointer, progress.flow, pointer_memory=True)
    assert progress.policy("leverb", "physics").config.memory_dim == 0  # the baseline keeps no readout memory
    policy = anchored.policy("physiflow", "kinematic")
    env = hierarchical_env(hierarchical_scene_env(mode="kinematic", from_pixels=True, image_size=SIZE,
                                                  scene_task="turn_around", seed=1).base_env, policy)
    td = env.rollout(12, policy)
    env.close()  # kinematically the anchor is the robot: the intent reads the odometry the env measures
    torch.testing.assert_close(td["next", "hierarchy", "origin"][:, -1], td["observation", "state"][:, 0])
    torch.testing.assert_close(td["next", "hierarchy", "turned"][:, 10, 0], td["observation", "odometry"][:, 10, 2],
                               atol=1e-4, rtol=0)
    with pytest.raises(ValueError, match="needs a readout"):
        PhysiFlowSystem(intent=pointer_system.intent, tracker=pointer_system.tracker, flow=pointer_system.flow,
                        pointer=pointer_system.pointer)


def test_the_pointer_example_draws_views_trains_and_adds_the_pointer_to_a_system(pointer_system, load_example,
                                                                                  tmp_path):
    base = pointer_system.save(tmp_path / "base")
    example = load_example("train_goal_pointer")
    report = example.main(["--views", str(tmp_path / "v"), "--val-views", str(tmp_path / "vv"), "--scenes", "2",
                           "--val-scenes", "1", "--steps", "3", "--batch-size", "8", "--channels", "8",
                           "--out", str(tmp_path / "out"), "--system", str(base)])
    assert report["train_views"] == 32 and report["held_out"]["views"] == 16
    assert json.loads((tmp_path / "out" / "pointer_report.json").read_text())["train_scenes"] == 2
    assert PhysiFlowSystem.load(tmp_path / "out" / "system").pointer.config.channels == 8
    with pytest.raises(ValueError, match="not held out"):
        example.main(["--views", str(tmp_path / "v"), "--val-views", str(tmp_path / "v"), "--steps", "1",
                      "--out", str(tmp_path / "out2")])


def test_the_last_seen_place_is_carried_by_the_odometry_while_the_object_is_out_of_view():
    from physiflow.modules.readout import POINTER_MEMORY_DIM, carry_pointed

    memory = torch.zeros(1, POINTER_MEMORY_DIM)
    seen = {"place": torch.tensor([[2.0, 0.0]]), "visible": torch.tensor([True])}
    pointed, memory = carry_pointed(seen, memory, torch.zeros(1, 4))
    torch.testing.assert_close(pointed["place"], seen["place"])
    torch.testing.assert_close(memory, torch.tensor([[2.0, 0.0, 1.0]]))
    # 1 m on and a quarter turn left later the object is out of view: it is 1 m ahead-right, i.e. at (0, -1)
    lost = {"place": torch.tensor([[9.0, 9.0]]), "visible": torch.tensor([False])}
    odometry = torch.tensor([[1.0, 0.0, math.pi / 2, 1.0]])
    pointed, kept = carry_pointed(lost, memory, odometry)
    assert bool(pointed["visible"][0]) and torch.equal(kept, memory)
    torch.testing.assert_close(pointed["place"], torch.tensor([[0.0, -1.0]]), atol=1e-6, rtol=0)
    # never seen: not visible, and the readout keeps its own estimate
    pointed, kept = carry_pointed(lost, torch.zeros(1, POINTER_MEMORY_DIM), odometry)
    assert not bool(pointed["visible"][0]) and torch.all(kept == 0)


def test_once_the_remembered_object_is_near_new_sightings_are_not_taken():
    from physiflow.modules.readout import POINTER_MEMORY_DIM, POINTER_NEAR_M, carry_pointed

    _, memory = carry_pointed({"place": torch.tensor([[2.0, 0.0]]), "visible": torch.tensor([True])},
                              torch.zeros(1, POINTER_MEMORY_DIM), torch.zeros(1, 4))
    odometry = torch.tensor([[1.8, 0.0, 0.0, 2.0]])  # walked on to 0.2 m short of it
    jumped = {"place": torch.tensor([[0.4, -2 * POINTER_NEAR_M]]), "visible": torch.tensor([True])}  # seen far off
    pointed, kept = carry_pointed(jumped, memory, odometry)
    torch.testing.assert_close(pointed["place"], torch.tensor([[0.2, 0.0]]), atol=1e-6, rtol=0)
    assert bool(pointed["visible"][0]) and torch.equal(kept, memory)
    pointed, kept = carry_pointed(jumped, memory, odometry, near_m=0.0)  # taking every sighting
    torch.testing.assert_close(pointed["place"], jumped["place"])
    # still far from the remembered place: a sighting is taken, however near it says the object is
    far_odometry = torch.tensor([[2.0 - 2 * POINTER_NEAR_M, 0.0, 0.0, 1.0]])
    close = {"place": torch.tensor([[0.5 * POINTER_NEAR_M, 0.0]]), "visible": torch.tensor([True])}
    pointed, kept = carry_pointed(close, memory, far_odometry)
    torch.testing.assert_close(pointed["place"], close["place"])
    # a first sighting is taken however near it is: there is nothing better to keep
    pointed, kept = carry_pointed(close, torch.zeros(1, POINTER_MEMORY_DIM), odometry)
    torch.testing.assert_close(pointed["place"], close["place"])
    assert kept[0, 2] == 1.0
    with pytest.raises(ValueError, match="near_m"):
        carry_pointed(close, memory, odometry, near_m=-1.0)


def test_a_hierarchy_refuses_an_intent_whose_memory_it_does_not_hold(pointer_system):
    from physiflow.modules.hierarchy import HierarchicalPolicy, HierarchyConfig, KinematicController, ReferencePlanner

    intent = pointer_system.readout.inference_module(pointer_system.intent, pointer=pointer_system.pointer,
                                                     remember=True)
    with pytest.raises(ValueError, match="memory_dim"):
        HierarchicalPolicy(intent=intent, planner=ReferencePlanner(), controller=KinematicController(),
                           config=HierarchyConfig(latent_dim=ORACLE_DIM))


def test_the_oracle_intent_carries_the_instructions_goal_by_the_odometry_in_closed_form():
    """``OracleIntent``: the scene's instruction features (start frame) moved into the current heading frame by the
    odometry, with the heading turned and the sweep around the goal as progress; the task's one-hot and side kept."""
    from tensordict import TensorDict

    from physiflow.modules.hierarchy import INTENT_MEMORY
    from physiflow.modules.readout import OracleIntent
    from physiflow.motion.tasks import ORACLE_PROGRESS, ORACLE_SIDE

    oracle = torch.zeros(1, ORACLE_DIM, dtype=torch.float64)
    oracle[0, task_id("navigate_circle")] = 1.0
    oracle[0, ORACLE_GOAL] = torch.tensor([2.0, 0.0])
    oracle[0, ORACLE_SIDE] = -1.0
    intent = OracleIntent(progress=True)
    assert intent.memory_width == PROGRESS_MEMORY_DIM
    memory = torch.zeros(1, PROGRESS_MEMORY_DIM, dtype=torch.float64)
    features = []
    for odometry in ([0.0, 0.0, 0.0, 0.0], [1.0, -1.0, math.pi / 2, 1.0]):  # at the start, then at (1, -1) facing +y
        td = TensorDict({("oracle", "instruction"): oracle, ("observation", "odometry"): torch.tensor([odometry],
                         dtype=torch.float64), INTENT_MEMORY: memory}, batch_size=[1])
        out = intent(td)
        memory = out[INTENT_MEMORY]
        features.append(out["z_vl"][0])
    torch.testing.assert_close(features[0][ORACLE_GOAL], torch.tensor([2.0, 0.0], dtype=torch.float64))
    # the goal (2, 0) seen from (1, -1) facing +y: (1, 1) in the start's frame, turned by -90 degrees
    torch.testing.assert_close(features[1][ORACLE_GOAL], torch.tensor([1.0, -1.0], dtype=torch.float64))
    assert features[1][task_id("navigate_circle")] == 1.0 and features[1][ORACLE_SIDE] == -1.0
    # heading turned: half of pi; around the goal the robot went from a bearing of 180 to 225 degrees: 1/8 loop
    torch.testing.assert_close(features[1][ORACLE_PROGRESS], torch.tensor([0.5, 0.125], dtype=torch.float64))
    without = OracleIntent(progress=False)
    assert without.memory_width == 0 and INTENT_MEMORY not in without.in_keys


def test_eval_tasks_runs_the_oracle_intent_when_named(pointer_system, tmp_path):
    """`eval tasks --variants oracle_intent` on a tiny system: its row is written; it is not a default variant."""
    from physiflow.eval.__main__ import main
    from physiflow.modules.system import VARIANTS

    folder = pointer_system.save(tmp_path / "system")
    out = tmp_path / "oracle.json"
    assert main(["tasks", "--system", str(folder), "--variants", "oracle_intent", "--modes", "kinematic",
                 "--tasks", "navigation_short", "--episodes", "1", "--videos", "none", "--out", str(tmp_path / "ev"),
                 "--json", str(out)]) == 0
    (row,) = json.loads(out.read_text())["rows"]
    assert row["variant"] == "oracle_intent" and set(row["tasks"]) == {"navigation_short"}
    assert "oracle_intent" not in VARIANTS


def test_a_system_runs_its_flow_with_the_oracle_intent_in_the_scene(pointer_system, swap_planner):
    """The ``oracle_intent`` variant: the scene's instruction features (``task_oracle`` at the start) drive the flow
    model in closed loop; a system whose planner reads ``z_vl`` cannot run it, and an unknown variant is named."""
    from physiflow.envs.suite import scene_env
    from physiflow.modules.flow import MotionFlowMatcher, MotionGeneratorConfig

    progress = _with_progress(pointer_system, swap_planner)
    for system, width in ((pointer_system, ORACLE_DIM), (progress, PROGRESS_ORACLE_DIM)):
        assert system.available("oracle_intent", "kinematic")
        policy = system.policy("oracle_intent", "kinematic")
        env = hierarchical_env(hierarchical_scene_env(mode="kinematic", from_pixels=False, image_size=SIZE,
                                                      scene_task="navigate_circle", seed=1).base_env, policy)
        td = env.rollout(6, policy)
        env.close()
        assert td["next", "hierarchy", "z_vl"].shape[-1] == width
    dm_env = scene_env(mode="kinematic", scene_task="navigate_sit", seed=2, image_size=SIZE)
    observation = dm_env.reset().observation["oracle/instruction"]
    task = dm_env.task
    start = task.reference.root_pos[:1], task.reference.heading[:1]
    np.testing.assert_allclose(observation, task_oracle("navigate_sit", task.motion.metadata, *start)[0])
    z_system = PhysiFlowSystem(intent=pointer_system.intent, tracker=pointer_system.tracker,
                               flow=MotionFlowMatcher(MotionGeneratorConfig(**{**pointer_system.flow.config.__dict__,
                                                                               "latent_dim": 16})))
    assert not z_system.available("oracle_intent", "physics")
    with pytest.raises(ValueError, match="cannot run"):
        z_system.policy("oracle_intent", "physics")
    with pytest.raises(ValueError, match="oracle_intent"):
        z_system.policy("perfect", "physics")


def test_what_the_measured_robot_sees_is_reframed_to_the_anchor_in_closed_form(pointer_system, swap_planner, tmp_path):
    """``reframe``: a point 1 m ahead of a robot at (1, 0) facing +y is (1, 1) in the start frame, which is where an
    anchor at the start facing +x has it, and a facing along that robot's heading points along +y there; a system
    with ``sighting_odometry="robot"`` reads the measured robot's odometry beside the anchor's and runs."""
    from physiflow.modules.hierarchy import SIGHTING_ODOMETRY
    from physiflow.modules.readout import reframe, reframe_point

    seen_from = torch.tensor([[1.0, 0.0, math.pi / 2, 0.0]], dtype=torch.float64)
    anchor = torch.tensor([[0.0, 0.0, 0.0, 0.0]], dtype=torch.float64)
    out = reframe({"goal": torch.tensor([[1.0, 0.0]], dtype=torch.float64),
                   "facing": torch.tensor([[1.0, 0.0]], dtype=torch.float64)}, seen_from, anchor)
    torch.testing.assert_close(out["goal"], torch.tensor([[1.0, 1.0]], dtype=torch.float64))
    torch.testing.assert_close(out["facing"], torch.tensor([[0.0, 1.0]], dtype=torch.float64))
    same = reframe_point(out["goal"], anchor, anchor)  # seen from the anchor itself: unchanged
    torch.testing.assert_close(same, out["goal"])
    anchored = swap_planner.with_planner(pointer_system, pointer_system.flow, odometry="anchor",
                                                      sighting_odometry="robot")
    anchored = PhysiFlowSystem.load(anchored.save(tmp_path / "sighting"))
    assert anchored.hierarchy.sighting_odometry == "robot"
    policy = anchored.policy("physiflow", "kinematic")
    assert SIGHTING_ODOMETRY in policy.intent.in_keys
    env = hierarchical_env(hierarchical_scene_env(mode="kinematic", from_pixels=True, image_size=SIZE,
                                                  scene_task="navigate_sit", seed=1).base_env, policy)
    td = env.rollout(6, policy)
    env.close()
    assert td["next", "hierarchy", "z_vl"].shape[-1] == ORACLE_DIM
    assert SIGHTING_ODOMETRY not in pointer_system.policy("physiflow", "kinematic").intent.in_keys
    with pytest.raises(ValueError, match="sighting_odometry"):
        dataclasses.replace(anchored.hierarchy, sighting_odometry="anchor")


def test_the_baseline_trains_by_dagger_on_a_system_whose_readout_keeps_a_memory(pointer_system, swap_planner):
    """The DAgger expert (the ground-truth motion through the system's tracker) is built with the system's own
    hierarchy, whose memory the readout keeps (a default hierarchy's width 0 was refused)."""
    from physiflow.trainers.system import SystemTrainingConfig, train_leverb

    progress = _with_progress(pointer_system, swap_planner)
    assert progress.hierarchy.memory_dim > 0
    net, history = train_leverb(progress, SystemTrainingConfig(leverb_iterations=1, leverb_frames=20))
    assert [h["frames"] for h in history] == [20] and not net.training

"""The whole system on tiny brains: folder round trip, policy variants, DAgger, export, nine-task evaluation."""

import dataclasses

import pytest
import torch

from physiflow.data.motion_chunks import task_latents
from physiflow.envs.scene_layout import EGO_FOVY_DEG, EGO_PITCH_DEG
from physiflow.eval.tasks import evaluate_tasks, run_episodes, summarize, wilson_interval, write_table
from physiflow.export import example_inputs, export_inference_path
from physiflow.modules.flow import MotionFlowMatcher
from physiflow.modules.hierarchy import (
    HierarchicalPolicy,
    HierarchyConfig,
    LatentVerbController,
    ReferencePlanner,
    TaskIntent,
    TrackerController,
    hierarchical_env,
    hierarchical_scene_env,
)
from physiflow.modules.intent import IntentCVAE
from physiflow.modules.leverb import LatentVerbConfig, LatentVerbPolicy
from physiflow.modules.system import PhysiFlowSystem
from physiflow.modules.tracker import MotionTracker, TrackerConfig
from physiflow.trainers.leverb import train_latent_verb_dagger

LATENT = 16


@pytest.fixture(scope="module")
def system(make_tiny_brains) -> PhysiFlowSystem:
    """Tiny brains; the intent reads the odometry and the scenes' default camera (the planner tests' does not)."""
    intent, flow, tracker = make_tiny_brains(LATENT, odometry=True, ego_pitch_deg=EGO_PITCH_DEG,
                                             ego_fovy_deg=EGO_FOVY_DEG)
    leverb = LatentVerbPolicy(LatentVerbConfig(latent_dim=LATENT, hidden=(32,)))
    return PhysiFlowSystem(intent=intent, tracker=tracker, flow=flow, flow_no_stage4=flow, leverb=leverb,
                           intent_no_curriculum=intent, flow_no_curriculum=flow)


def _first_actions(system: PhysiFlowSystem, variant: str, mode: str) -> torch.Tensor:
    policy = system.policy(variant, mode)
    env = hierarchical_env(hierarchical_scene_env(mode="kinematic" if mode == "kinematic" else "physics",
                                                  from_pixels=True, image_size=32, scene_task="turn_left",
                                                  seed=1).base_env, policy)
    actions = env.rollout(6, policy)["action"]
    env.close()  # frees each renderer on the thread whose GL context it uses
    return actions


def test_folder_round_trip_gives_the_same_actions(system, tmp_path):
    loaded = PhysiFlowSystem.load(system.save(tmp_path / "system"))
    for variant, mode in (("physiflow", "physics"), ("leverb", "physics"), ("physiflow", "kinematic"),
                          ("no_curriculum", "open_loop")):
        torch.manual_seed(0)
        ours = _first_actions(system, variant, mode)
        torch.manual_seed(0)
        torch.testing.assert_close(_first_actions(loaded, variant, mode), ours)
    assert not system.available("leverb", "kinematic")
    anchored = dataclasses.replace(system.hierarchy, odometry="anchor")
    assert system.policy("physiflow", "physics", hierarchy=anchored).config.odometry == "anchor"
    assert system.policy("leverb", "physics", hierarchy=anchored).config.odometry == "robot"  # no planner, no anchor
    with pytest.raises(ValueError, match="cannot run"):
        system.policy("leverb", "open_loop")
    with pytest.raises(FileNotFoundError, match=r"system\.json"):
        PhysiFlowSystem.load(tmp_path / "nowhere")


def test_exported_graphs_match_the_eager_modules(system, tmp_path):
    errors = export_inference_path(system, tmp_path)
    assert set(errors) == {"intent_prior", "flow_sampler", "tracker"} and max(errors.values()) < 1e-5
    inputs = example_inputs(system, batch=3, seed=7)
    traced = torch.jit.load(str(tmp_path / "flow_sampler.pt"))
    with torch.no_grad():
        eager = system.flow.sample(*inputs["flow_sampler"][:2], noise=inputs["flow_sampler"][2])
        torch.testing.assert_close(traced(*inputs["flow_sampler"]), eager)


def test_dagger_aggregates_expert_labels():
    tracker = MotionTracker(TrackerConfig(student_dim=506, teacher_dim=755))
    intent = TaskIntent(task_latents(LATENT))
    expert = HierarchicalPolicy(intent=intent, planner=ReferencePlanner(), controller=TrackerController(
        tracker), config=HierarchyConfig(latent_dim=LATENT, state_root="expert"),
        action_key="expert_action")
    net = LatentVerbPolicy(LatentVerbConfig(latent_dim=LATENT, hidden=(32,)))
    learner = HierarchicalPolicy(intent=intent, planner=None, controller=LatentVerbController(net),
                                 config=HierarchyConfig(latent_dim=LATENT))
    env = hierarchical_env(hierarchical_scene_env(mode="physics", scene_task="raise_arm").base_env, expert, learner)
    history = train_latent_verb_dagger(env, expert, learner, net, iterations=2, frames_per_iteration=16,
                                       fit_steps=20, progress=False)
    assert [h["frames"] for h in history] == [16, 32] and [h["beta"] for h in history] == [1.0, 0.0]
    assert history[0]["action_gap_rms"] == 0.0  # beta = 1: the expert acted
    assert all(h["mse"] < 1.0 for h in history)


def test_wilson_interval():
    assert wilson_interval(0, 5)[0] == 0.0 and wilson_interval(0, 5)[1] == pytest.approx(0.4345, abs=1e-3)
    assert wilson_interval(5, 5)[0] == pytest.approx(0.5655, abs=1e-3)
    lo, hi = wilson_interval(3, 10)
    assert lo < 0.3 < hi


def test_task_evaluation_writes_table_ii(system, tmp_path):
    records = run_episodes(system, "ground_truth_motion", "kinematic", "raise_arm", episodes=1, seed=2,
                           video=tmp_path / "video.mp4")
    assert records[0]["success"] and (tmp_path / "video.mp4").stat().st_size > 0
    records += [{**records[0], "variant": "leverb", "mode": "physics", "success": False}]
    rows = summarize(records)
    write_table(rows, tmp_path)
    table = (tmp_path / "table2.md").read_text()
    assert "ground_truth_motion (kinematic) | 100 [21, 100]" in table and "leverb (physics) | 0 [0, 79]" in table
    assert (tmp_path / "table2.csv").is_file() and (tmp_path / "table2.json").is_file()


def test_task_evaluation_in_two_processes_gives_the_records_of_one(system, tmp_path):
    kwargs = {"variants": ("ground_truth_motion",), "modes": ("kinematic",), "tasks": ("raise_arm", "turn_left"),
              "episodes": 1, "seed": 3, "videos": (), "progress": False}
    one = evaluate_tasks(system, tmp_path / "one", **kwargs)
    two = evaluate_tasks(system, tmp_path / "two", workers=2, **kwargs)
    assert one == two
    assert (tmp_path / "one" / "episodes.json").read_text() == (tmp_path / "two" / "episodes.json").read_text()
    with pytest.raises(ValueError, match="workers must be >= 1"):
        evaluate_tasks(system, tmp_path, workers=0)


def test_eval_table_merges_task_results_and_refuses_ones_that_do_not_match(tmp_path):
    """`eval table A.json B.json`: one Table II (with the falls) from runs on the same episodes, a row from several
    files on different tasks; a result on other episodes or a row's task given twice is refused, naming the file."""
    import json

    from physiflow.eval.__main__ import main

    def result(variant, success, fell, episodes=2, task="raise_arm"):
        records = [{"task": task, "variant": variant, "mode": "physics", "seed": i, "success": success,
                    "fell": fell, "steps": 10, "outcome": {}} for i in range(episodes)]
        return {"episodes": episodes, "seed": 0, "pushes": 0.0, "planning_anchor": "reference",
                "rows": summarize(records), "episode_records": records}

    paths = {name: tmp_path / f"{name}.json" for name in ("a", "b", "other", "anchored", "a_turn")}
    for name, value in (("a", result("physiflow", True, False)), ("b", result("leverb", False, True)),
                        ("other", result("no_stage4", True, False, episodes=3)),
                        ("anchored", {**result("no_stage4", True, False), "odometry": "anchor"}),
                        ("a_turn", result("physiflow", False, False, task="turn_left"))):
        paths[name].write_text(json.dumps(value))
    out = tmp_path / "merged.json"
    assert main(["table", str(paths["a"]), str(paths["b"]), "--out", str(tmp_path / "t"), "--json", str(out)]) == 0
    table = (tmp_path / "t" / "table2.md").read_text()
    assert "| physiflow (physics) | 100 [34, 100] | 100.0 | 0 / 2 |" in table
    assert "| leverb (physics) | 0 [0, 66] | 0.0 | 2 / 2 |" in table
    assert [r["method"] for r in json.loads(out.read_text())["rows"]] == ["physiflow (physics)", "leverb (physics)"]
    split = [str(paths["a"]), str(paths["a_turn"])]
    assert main(["table", *split, "--out", str(tmp_path / "t2"), "--json", str(out)]) == 0
    (row,) = json.loads(out.read_text())["rows"]  # one row from two files, on raise arm and turn left
    assert set(row["tasks"]) == {"raise_arm", "turn_left"} and row["average"] == 0.5
    for bad, message in (([paths["a"], paths["other"]], "'episodes': 3"), ([paths["a"], paths["a"]], "already in"),
                         ([paths["a"], paths["anchored"]], "'odometry': 'anchor'.*'odometry': 'robot'")):
        with pytest.raises(SystemExit, match=message):
            main(["table", *map(str, bad), "--out", str(tmp_path / "t"), "--json", str(out)])


def test_ground_truth_task_evaluation_needs_no_system(tmp_path, capsys):
    """`eval tasks --tracker`: the ground-truth motion through a tracker alone, no rendering, each episode's
    predicate figures in the JSON; usage errors before any work."""
    import json

    from physiflow.eval.__main__ import main

    tracker = MotionTracker(TrackerConfig(student_dim=506, teacher_dim=755))
    path = tracker.save(tmp_path / "tracker.safetensors")
    out = tmp_path / "result.json"
    assert main(["tasks", "--tracker", str(path), "--tasks", "raise_arm", "--modes", "physics", "--episodes", "1",
                 "--pushes", "0.3", "--videos", "all", "--out", str(tmp_path / "eval"), "--json", str(out)]) == 0
    assert (tmp_path / "eval" / "videos" / "ground_truth_motion_physics_raise_arm.mp4").stat().st_size > 0
    result = json.loads(out.read_text())
    assert result["pushes"] == 0.3
    (row,) = result["rows"]
    assert row["variant"] == "ground_truth_motion" and set(row["tasks"]) == {"raise_arm"}
    (episode,) = result["episode_records"]
    assert "hand_above_head_m" in episode["outcome"] and isinstance(episode["outcome"]["success"], bool)
    assert main(["tasks", "--tracker", str(path), "--tasks", "raise_arm", "--modes", "physics", "--episodes", "1",
                 "--videos", "none", "--out", str(tmp_path / "quiet"), "--json", str(out)]) == 0
    assert not (tmp_path / "quiet" / "videos").exists() or not any((tmp_path / "quiet" / "videos").iterdir())
    for bad, message in ((["--episodes", "0"], "must be > 0"), (["--json", str(tmp_path)], "is a folder"),
                         (["--variants", "physiflow"], "need a system"), (["--pushes", "-1"], "--pushes must be"),
                         (["--videos", "fly"], "--videos: unknown")):
        args = ["tasks", "--tracker", str(path), "--json", str(out), *bad]
        with pytest.raises(SystemExit) as exit_info:
            main(args)
        assert exit_info.value.code == 2 and message in capsys.readouterr().err


def test_eval_tasks_runs_a_system_with_another_tracker_where_both_are_given(system, tmp_path):
    from physiflow.eval.__main__ import task_system
    from physiflow.modules.system import GroundTruthSystem, PhysiFlowSystem
    from physiflow.modules.tracker import MotionTracker, TrackerConfig

    folder = system.save(tmp_path / "system")
    other = MotionTracker(TrackerConfig(student_dim=506, teacher_dim=755, hidden=(16,)))
    path = other.save(tmp_path / "other.safetensors")
    swapped = task_system(folder, path)
    assert isinstance(swapped, PhysiFlowSystem) and swapped.tracker.config.hidden == (16,)
    assert task_system(folder, None).tracker.config.hidden == system.tracker.config.hidden
    assert isinstance(task_system(None, path), GroundTruthSystem)


def test_intent_evaluation_scores_held_out_episodes_with_the_goal_probe(system, tmp_path, capsys):
    """`eval intent`: Table I, z_use_gap and goal_probe_r2 (pooled and per task) on fresh episodes."""
    import json

    from physiflow.eval.__main__ import main

    folder = system.save(tmp_path / "system")
    out = tmp_path / "intent.json"
    assert main(["intent", "--system", str(folder), "--episodes", "9", "--probe-episodes", "9", "--workers", "1",
                 "--out", str(tmp_path / "data"), "--json", str(out)]) == 0
    result = json.loads(out.read_text())
    metrics = result["metrics"]
    assert {"z_use_gap", "goal_probe_r2", "recon_post", "recon_prior", "kl"} <= set(metrics)
    assert metrics["goal_probe_r2"] <= 1.0 and result["samples"]["test"] > 0
    assert set(result["goal_probe_r2_per_task"]) <= {"navigation_long", "navigation_short", "navigate_sit",
                                                     "navigate_circle", "stand_up", "locomotion", "turn_around",
                                                     "turn_left"}  # raise_arm has no goal
    assert result["seeds"]["test"] != result["seeds"]["probe"]
    assert "goal_probe_r2" in capsys.readouterr().out


def test_the_shipped_system_loads_without_a_folder():
    from physiflow.checkpoints import SHIPPED_SYSTEM

    if not (SHIPPED_SYSTEM / "system.json").is_file():
        pytest.skip("no shipped system folder in this checkout")
    system = PhysiFlowSystem.load()
    assert system.flow is not None and system.leverb is not None and not system.intent.training
    assert float(system.intent.motion_std.min()) > 0  # the CVAE's fitted statistics travel with it
    for variant in ("physiflow", "no_curriculum", "leverb", "ground_truth_motion"):  # every variant's hierarchy builds
        assert system.policy(variant, "physics").config.memory_dim == (0 if variant == "leverb"
                                                                       else system.hierarchy.memory_dim)


def test_configs_come_back_from_json_with_their_tuples_and_unknown_fields_named():
    import json

    from physiflow.modules.checkpoint import config_from_dict

    hierarchy = HierarchyConfig(state_key=("observation", "state"))
    raw = json.loads(json.dumps(__import__("dataclasses").asdict(hierarchy)))
    assert config_from_dict(HierarchyConfig, raw) == hierarchy  # the list became a tuple again
    tracker = config_from_dict(TrackerConfig, {"hidden": [64, 32], "student_dim": 506, "teacher_dim": 755})
    assert tracker.hidden == (64, 32) and tracker.future_steps == TrackerConfig(506, 755).future_steps
    with pytest.raises(ValueError, match=r"file.json: unknown HierarchyConfig fields \['wings'\]"):
        config_from_dict(HierarchyConfig, {"wings": 2}, source="file.json")


def test_every_brain_loads_in_eval_mode_on_the_device_asked(system, tmp_path):
    folder = system.save(tmp_path / "system")
    for cls, name in ((MotionTracker, "tracker"), (MotionFlowMatcher, "flow"), (LatentVerbPolicy, "leverb"),
                      (IntentCVAE, "intent_cvae")):
        brain = cls.load(folder / f"{name}.safetensors", device="cpu")
        assert not brain.training and next(brain.parameters()).device.type == "cpu"


def test_the_packages_export_every_brain_and_loss_by_name():
    import physiflow.losses
    import physiflow.modules

    for package in (physiflow.modules, physiflow.losses):
        for name in package.__all__:
            value = getattr(package, name)
            assert value.__name__ == name and value.__module__.startswith(package.__name__ + ".")
    with pytest.raises(AttributeError, match="has no attribute 'ChunkExecutor'"):
        physiflow.modules.ChunkExecutor  # noqa: B018


def test_latent_verb_loss_reads_only_the_keys_set_with_set_keys():
    from tensordict import TensorDict

    from physiflow.losses import LatentVerbBCLoss

    net = LatentVerbPolicy(LatentVerbConfig(latent_dim=LATENT, hidden=(8,)))
    batch = TensorDict({"input": torch.randn(4, LATENT + 465), "target": torch.randn(4, 29)}, batch_size=[4])
    loss = LatentVerbBCLoss(net)
    loss.set_keys(input="obs", target="expert_action")
    renamed = TensorDict({"obs": batch["input"], "expert_action": batch["target"]}, batch_size=[4])
    assert set(loss.in_keys) == set(renamed.keys())
    out = loss(renamed)
    assert set(out.keys()) == set(loss.out_keys)
    torch.testing.assert_close(out["loss_bc"], (net(batch["input"]) - batch["target"]).square().mean())


def test_train_system_runs_every_stage_and_the_baseline_at_a_tiny_scale(tmp_path):
    from physiflow.trainers.system import SystemTrainingConfig, train_system

    config = SystemTrainingConfig(episodes=9, intent_steps=4, flow_steps=4, finetune_steps=2, leverb_iterations=1,
                                  leverb_frames=50)
    system, report = train_system(tmp_path, config)
    assert list(report["seconds"]) == ["stage1_tracker_load", "stage2_dataset", "stage2_intent", "stage3_flow",
                                       "stage4_finetune", "leverb_dagger"]
    assert len(report["flow_curve"]) == 4 and len(report["stage4_curve"]) == 2 and report["samples"] > 0
    loaded = PhysiFlowSystem.load(tmp_path / "system")
    assert all(loaded.available(v, "physics") for v in ("physiflow", "no_stage4", "leverb"))
    for name, value in system.leverb.state_dict().items():  # the trained baseline is the one saved
        torch.testing.assert_close(loaded.leverb.state_dict()[name], value, msg=name)


def test_the_training_command_line_sets_every_config_field_and_reads_no_flags_as_set():
    from physiflow.trainers.system import SystemTrainingConfig, system_training_parser

    parser = system_training_parser()
    defaults = vars(parser.parse_args([]))
    assert defaults.pop("out").name == "system" and SystemTrainingConfig(**defaults) == SystemTrainingConfig()
    args = vars(parser.parse_args(["--no-curriculum-ablation", "--no-intent-odometry", "--flow-steps", "7"]))
    assert args["no_curriculum_ablation"] is True and args["intent_odometry"] is False and args["flow_steps"] == 7


def test_train_system_reuses_a_stage_3_flow_and_runs_only_stage_4_on_it(tmp_path):
    from physiflow.trainers.system import SystemTrainingConfig, train_system

    first, _ = train_system(tmp_path / "first", SystemTrainingConfig(episodes=9, intent_steps=2, flow_steps=2,
                                                                     finetune_steps=1, leverb_iterations=0))
    first.flow_no_stage4.save(tmp_path / "stage3.safetensors")
    first.intent.save(tmp_path / "intent.safetensors")
    config = SystemTrainingConfig(dataset=str(tmp_path / "first" / "dataset"), finetune_steps=2, leverb_iterations=0,
                                  intent=str(tmp_path / "intent.safetensors"),
                                  flow=str(tmp_path / "stage3.safetensors"))
    system, report = train_system(tmp_path / "second", config)
    assert "flow_curve" not in report and len(report["stage4_curve"]) == 2
    for name, value in first.flow_no_stage4.state_dict().items():  # stage 4 starts from the flow given
        torch.testing.assert_close(system.flow_no_stage4.state_dict()[name], value, msg=name)
    assert any(not torch.equal(system.flow.state_dict()[n], v) for n, v in first.flow_no_stage4.state_dict().items())


def test_a_damaged_system_folder_is_refused_naming_the_file(system, tmp_path):
    import json

    folder = system.save(tmp_path / "system")
    index = folder / "system.json"
    good = index.read_text()
    index.write_text(good[:-20])
    with pytest.raises(ValueError, match=r"system\.json.*not valid JSON"):
        PhysiFlowSystem.load(folder)
    index.write_text(json.dumps({"hierarchy": {}}))
    with pytest.raises(ValueError, match="incomplete system index"):
        PhysiFlowSystem.load(folder)
    index.write_text(good)
    (folder / "leverb.safetensors").rename(folder / "moved.safetensors")
    with pytest.raises(ValueError, match=r"brain files missing.*leverb: leverb\.safetensors"):
        PhysiFlowSystem.load(folder)
    (folder / "moved.safetensors").rename(folder / "leverb.safetensors")
    payload = json.loads(good)
    payload["hierarchy"]["horizon"] = 12
    payload["hierarchy"]["execute"] = 5
    index.write_text(json.dumps(payload))
    with pytest.raises(ValueError, match=r"flow\.chunk_frames = 10 \(system\.json: horizon 12\)"):
        PhysiFlowSystem.load(folder)


def test_a_damaged_dataset_index_is_refused_naming_the_file(tmp_path):
    from physiflow.data.vla_dataset import VLADataset

    (tmp_path / "index.json").write_text("{not json")
    with pytest.raises(ValueError, match=r"index\.json.*not valid JSON"):
        VLADataset(tmp_path)
    (tmp_path / "index.json").write_text("[]")
    with pytest.raises(ValueError, match="needs an 'episodes' list"):
        VLADataset(tmp_path)


def test_a_config_built_text_tower_loads_without_transformers_warnings(system, tmp_path, caplog):
    import logging

    path = system.intent.save(tmp_path / "intent.safetensors")
    with caplog.at_level(logging.WARNING, logger="transformers"):
        IntentCVAE.load(path)
    assert not [r for r in caplog.records if "token_id" in r.getMessage()]
    text = IntentCVAE.load(path).text
    config = text.get_base_model().config if hasattr(text, "get_base_model") else text.config
    assert config.bos_token_id is None and config.eos_token_id is None


def test_the_scene_runs_the_trackers_own_servos():
    from physiflow.envs import make_dm_env
    from physiflow.robot import SERVO_SCHEMES, pd_gain_arrays

    env = make_dm_env("scene", scene_task="raise_arm", mode="physics", pd_gains="armature")
    kp, _ = pd_gain_arrays(SERVO_SCHEMES["armature"].gains)
    assert env.physics.model.actuator_gainprm[:, 0] == pytest.approx(kp)


def test_stage4_samples_carry_the_latent_of_the_dataset_sample_at_their_episode_and_frame(tmp_path):
    from physiflow.data.vla_dataset import VLADatasetConfig, generate_vla_dataset
    from physiflow.trainers.system import stage4_samples

    dataset = generate_vla_dataset(tmp_path, VLADatasetConfig(episodes=2, image_size=32, tasks=("turn_left",
                                   "raise_arm"), extra_time=0.0, language_only_fraction=1.0), progress=False)
    z = torch.randn(len(dataset), LATENT)
    torch.manual_seed(0)
    tracker = MotionTracker(TrackerConfig(student_dim=506, teacher_dim=755))
    samples = stage4_samples(tracker, dataset, z, episodes=2)
    assert len(samples) > 2 and set(samples["motion_index"].tolist()) == {0, 1}
    data = dataset.data
    for i in range(len(samples)):
        episode = dataset.episodes[int(samples["motion_index"][i])]["episode"]
        row = int(torch.nonzero((data["episode"] == episode) & (data["frame"] == samples["frame"][i])))
        torch.testing.assert_close(samples["z_vl"][i], z[row])
        torch.testing.assert_close(samples["state"][i], data["state_heading"][row], atol=1e-5, rtol=0)


@pytest.mark.parametrize(("anchor", "leash"), [("robot", []), ("leashed", ["--planning-leash", "0.3"])])
def test_eval_tasks_plans_from_the_anchor_asked_for(system, tmp_path, capsys, anchor, leash):
    import json

    from physiflow.eval.__main__ import main

    folder = system.save(tmp_path / "system")
    out = tmp_path / "result.json"
    assert main(["tasks", "--system", str(folder), "--variants", "physiflow", "--modes", "kinematic", "--tasks",
                 "raise_arm", "--episodes", "1", "--planning-anchor", anchor, *leash, "--out", str(tmp_path / "eval"),
                 "--json", str(out)]) == 0
    result = json.loads(out.read_text())
    assert result["planning_anchor"] == anchor
    assert result["planning_leash_m"] == (0.3 if leash else None)
    for bad, message in ((["--planning-anchor", "nowhere"], "--planning-anchor: unknown 'nowhere'"),
                         (["--planning-leash", "0.3"], "--planning-leash: only the leashed anchor"),
                         (["--planning-anchor", "leashed", "--planning-leash", "0"], "--planning-leash")):
        with pytest.raises(SystemExit) as exit_info:
            main(["tasks", "--system", str(folder), *bad, "--json", str(out)])
        assert exit_info.value.code == 2 and message in capsys.readouterr().err


def test_eval_tasks_reads_the_odometry_source_asked_for(system, tmp_path, capsys):
    import json

    from physiflow.eval.__main__ import main

    folder = system.save(tmp_path / "system")
    out = tmp_path / "result.json"
    assert main(["tasks", "--system", str(folder), "--variants", "physiflow", "--modes", "kinematic", "--tasks",
                 "turn_left", "--episodes", "1", "--odometry", "anchor", "--out", str(tmp_path / "eval"),
                 "--json", str(out)]) == 0
    assert json.loads(out.read_text())["odometry"] == "anchor"
    with pytest.raises(SystemExit) as exit_info:
        main(["tasks", "--system", str(folder), "--odometry", "imu", "--json", str(out)])
    assert exit_info.value.code == 2 and "--odometry: unknown 'imu'" in capsys.readouterr().err


def test_the_leverb_example_retrains_the_baseline_through_the_systems_tracker(make_tiny_brains, load_example,
                                                                              tmp_path):
    """``examples/retrain_leverb.py``: a new system folder whose baseline is the one DAgger trained (one
    iteration), with every other brain kept and the history beside it; bad sizes are refused before any work."""
    import json

    intent, flow, tracker = make_tiny_brains()
    base = PhysiFlowSystem(intent=intent, tracker=tracker, flow=flow).save(tmp_path / "base")
    example = load_example("retrain_leverb")
    with pytest.raises(SystemExit):
        example.main(["--system", str(base), "--out", str(tmp_path / "bad"), "--frames", "0"])
    assert not (tmp_path / "bad").exists()
    assert example.main(["--system", str(base), "--out", str(tmp_path / "out"), "--iterations", "1",
                         "--frames", "40"]) == 0
    report = json.loads((tmp_path / "out" / "report.json").read_text())
    assert [h["frames"] for h in report["leverb_dagger"]] == [40]
    loaded = PhysiFlowSystem.load(tmp_path / "out" / "system")
    assert loaded.available("leverb", "physics")
    for name, value in flow.state_dict().items():  # the planner is the base's
        torch.testing.assert_close(loaded.flow.state_dict()[name], value, msg=name)

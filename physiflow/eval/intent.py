"""The intent CVAE judged on episodes it was not trained on: Table I metrics, ``z_use_gap`` and the goal probe.

Two fresh VLA datasets are generated with seeds of their own (kinematic replay in randomised scenes, at the
model's image size): the *probe* episodes, on which the goal probe's ridge regression is fitted and in which
retrieval searches, and the *test* episodes, on which every metric is scored
(:func:`~physiflow.eval.intent_metrics.intent_metrics`).
"""

from __future__ import annotations

from pathlib import Path

from physiflow.data.vla_dataset import VLADatasetConfig, generate_vla_dataset, views_tag
from physiflow.eval.intent_metrics import intent_metrics
from physiflow.modules.intent import IntentCVAE
from physiflow.modules.tokenizer import load_tokenizer
from physiflow.trainers.intent import prepare_samples

PROBE_SEED, TEST_SEED = 3_001, 3_002  # dataset seeds no training run of ours uses


def held_out_samples(root: str | Path, *, episodes: int, seed: int, views: dict, tokenizer, workers: int = 2):
    """Model inputs of ``episodes`` freshly generated episodes (cached in ``root``; the tasks in turn) with the
    scene ``views`` (:attr:`IntentCVAE.scene_views`)."""
    config = VLADatasetConfig(episodes=episodes, seed=seed, **views)
    return prepare_samples(generate_vla_dataset(root, config, workers=workers), tokenizer)


def held_out_sets(out: str | Path, *, views: dict, tokenizer, episodes: int = 45, probe_episodes: int = 90,
                  workers: int = 2):
    """``(probe, test)``: the model inputs of the probe's and the test's fresh episodes for scene ``views``,
    cached under ``out`` in folders named by the views (``probe_<views_tag>``, ``test_<views_tag>``)."""
    tag = views_tag(views)
    probe = held_out_samples(Path(out) / f"probe_{tag}", episodes=probe_episodes, seed=PROBE_SEED, views=views,
                             tokenizer=tokenizer, workers=workers)
    test = held_out_samples(Path(out) / f"test_{tag}", episodes=episodes, seed=TEST_SEED, views=views,
                            tokenizer=tokenizer, workers=workers)
    return probe, test


def evaluate_intent(model: IntentCVAE, out: str | Path, *, episodes: int = 45, probe_episodes: int = 90,
                    siglip: str | None = None, workers: int = 2) -> dict:
    """Metrics of ``model`` on ``episodes`` test episodes, the probe fitted on ``probe_episodes`` others;
    per-task goal-probe R^2 too. Datasets are cached under ``out``."""
    views = model.scene_views
    probe, test = held_out_sets(out, views=views, tokenizer=load_tokenizer(siglip), episodes=episodes,
                                probe_episodes=probe_episodes, workers=workers)
    metrics = intent_metrics(model, test, gallery=probe, probe_per_task=True)
    prefix = "goal_probe_r2["
    per_task = {key[len(prefix):-1]: metrics.pop(key) for key in list(metrics) if key.startswith(prefix)}
    return {"metrics": metrics, "goal_probe_r2_per_task": per_task,
            "samples": {"test": len(test["task_id"]), "probe": len(probe["task_id"])},
            "episodes": {"test": episodes, "probe": probe_episodes},
            "seeds": {"test": TEST_SEED, "probe": PROBE_SEED}, **views,
            "targets": {"goal_probe_r2": 0.8, "z_use_gap": 0.01, "progress_probe_r2": 0.8}}

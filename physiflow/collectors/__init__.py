"""Collection of rollouts: the stage-4 data, the student tracker in closed loop on task motions
(:func:`~physiflow.collectors.tracker_rollouts.collect_tracker_rollouts`). Policies run in torchrl's own
collectors (``Collector``, ``MultiSyncCollector``) over :func:`~physiflow.modules.hierarchy.hierarchical_scene_env`."""

"""Datasets: the VLA dataset (scenes, views, instructions, executed motion; :mod:`~physiflow.data.vla_dataset`)
and the motion-chunk datasets of the planners (:mod:`~physiflow.data.motion_chunks`)."""

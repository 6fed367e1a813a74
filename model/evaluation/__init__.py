"""Evaluation: the NAVSIM v1 PDM scorer, baseline planners, anchors, nuScenes open-loop metric, pictures.

Entry points: ``model.evaluation.pdm.PDMScorer``, ``model.evaluation.baselines.Planner``,
``model.evaluation.runner.evaluate``, ``model.evaluation.anchors.train_anchors``,
``model.evaluation.nuscenes.open_loop_metrics``, ``model.evaluation.pictures``.
"""

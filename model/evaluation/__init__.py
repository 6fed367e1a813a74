"""Evaluation: the PDM scorer (NAVSIM v1 PDMS, v2 EPDMS), baseline planners, anchors, reactive traffic,
nuScenes open-loop metric, pictures.

Entry points: ``model.evaluation.pdm.PDMScorer`` (``EPDMS_CONFIG`` for NAVSIM v2),
``model.evaluation.baselines.Planner``, ``model.evaluation.runner.evaluate`` (PDMS),
``model.evaluation.epdms.evaluate_epdms`` / ``score_epdms`` (EPDMS), ``model.evaluation.reactive``,
``model.evaluation.anchors.train_anchors``, ``model.evaluation.nuscenes.open_loop_metrics``,
``model.evaluation.pictures``.
"""

"""Evaluation: the PDM scorer (NAVSIM v1 PDMS, v2 EPDMS), baseline planners, anchors, reactive traffic,
the evaluations of a trained WorldDrive, FID / FVD, nuScenes open-loop metric, pictures.

Entry points: ``model.evaluation.pdm.PDMScorer`` (``EPDMS_CONFIG`` for NAVSIM v2),
``model.evaluation.baselines.Planner``, ``model.evaluation.runner.evaluate`` (PDMS),
``model.evaluation.epdms.evaluate_epdms`` / ``score_epdms`` (EPDMS), ``model.evaluation.reactive``,
``model.evaluation.anchors`` (``train_anchors``, ``anchor_targets``, ``counterfactual_anchor``),
``model.evaluation.plan`` (``eval plan``: ``evaluate_model``, ``evaluate_model_epdms``),
``model.evaluation.world_model`` (``eval world-model``: ``evaluate_world_model``),
``model.evaluation.planner_heads`` (``eval planner-heads``: ``collect_head_inputs``,
``diagnose_heads``), ``model.evaluation.generative_metrics`` (FID / FVD),
``model.evaluation.nuscenes.open_loop_metrics``, ``model.evaluation.pictures``. The ``worlddrive
eval`` commands are registered by ``model.evaluation.cli``. Nothing here imports ``model.training``.
"""

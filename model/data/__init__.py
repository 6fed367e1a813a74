"""The procedural driving benchmark's data: road networks, traffic, IDM expert, camera, samples.

Entry points: ``model.data.generate.make_sample(split, index)`` / ``ProceduralDataset`` (procedural
samples; ``"hard"`` is ``model.data.hard``: signals, reactive traffic, two-stage follow-ups),
``model.data.sources`` (``--data``: procedural, or the real-format readers ``model.data.openscene``
(NAVSIM / OpenScene with ``model.data.nuplan_map``) and ``model.data.nuscenes``), ``DrivingSample``
and ``AgentInput`` (``model.data.sample``), ``render_view`` (``model.data.camera``). The scene-building
steps both procedural splits share are ``model.data.scene_builder``.
"""

"""The procedural driving benchmark's data: road networks, traffic, IDM expert, camera, samples.

Entry points: ``model.data.generate.make_sample(split, index)`` / ``ProceduralDataset`` (procedural
samples; ``"hard"`` is ``model.data.hard``: signals, reactive traffic, two-stage follow-ups),
``model.data.navsim.load_navsim_split`` (real NAVSIM/OpenScene data), ``DrivingSample``
and ``AgentInput`` (``model.data.sample``), ``render_view`` (``model.data.camera``). The scene-building
steps both procedural splits share are ``model.data.scene_builder``.
"""

"""Request and response models, one module per resource: ``plan``, ``simulate``, ``web``, ``errors``;
``frames`` holds the camera-frame part that ``/plan`` and ``/simulate`` share."""

"""The ``/plan`` engine without FastAPI: ``api`` (decode_request, batch, predict, unbatch,
encode_response around the model), ``batcher`` (the micro-batcher), ``cost`` (its learnt batch times),
``service`` (the lifespan component: load, warm up, admit, submit, drain) and ``metrics``."""

"""The HTTP routes, one router per resource: ``plan``, ``simulate``, ``health`` (probes, metrics,
info) and ``web`` (the browser page and its helpers). They speak HTTP only; the work is done by the
components they get through ``service.deps``."""

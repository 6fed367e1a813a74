"""The browser page's parts: ``static/`` (the page), ``scenes`` (the benchmark scenes it offers) and
``plots`` (its two pictures); the routes are ``service.routes.web``."""

"""The HTTP API's routers, one module per resource; the app factory is
:func:`service.api.create_app`."""

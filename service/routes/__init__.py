"""The HTTP API's routers, one module per resource (issue 16, item 6); the app factory is
:func:`service.api.create_app`."""

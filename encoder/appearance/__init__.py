"""Appearance models of the paper (section 3): local appearance (``la``) and texture (``tex``)."""

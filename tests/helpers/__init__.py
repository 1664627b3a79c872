"""Helpers the tests share (imported as modules; fixtures stay in the conftest files).

``factories``
    Small random speaker models and corpora written through the real writer.
``face_model``
    A speaker model of the demo face's geometry, built without rendering a corpus.
``files``
    Corpus archives (zip, tar), mutated corpora, file listings.
``waiting``
    Free loopback ports and bounded waits.
``service``
    The service under test: settings, an OpenAPI-checked client, the admin key.
``processes``
    Processes of a meeting started together, and their HTTP status pages.
"""

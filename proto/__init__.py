"""Pure contracts shared by every facecodec process.

``proto`` holds the camera conventions, the speaker-model artifact type and its file format, and
(later) the wire format and FAP tables. It imports only numpy and the standard library: no I/O
beyond bytes in and bytes out, no zenoh, no environment reads.
"""

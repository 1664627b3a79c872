"""Pure contracts shared by every facecodec process.

``proto`` holds the camera conventions, the speaker-model artifact type and its file format, the
wire format, SFrame sealing, the lip-contact rule and the FAP tables. It imports only numpy,
scipy (the FAP fit's least squares, :mod:`proto.fap`) and the standard library: no I/O beyond
bytes in and bytes out, no zenoh, no environment reads.
"""

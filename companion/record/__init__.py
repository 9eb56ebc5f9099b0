"""Recordings of what the daemon consumed and decided (MCAP, Foxglove schemas) and their replay.

``config``: the ``record`` section; ``schemas``: the channels and their JSON schemas;
``recorder``: the writer the daemon calls (rotation, disk floor, flushed every second);
``reader``: a recording read back, with clear errors; ``replay``: ``companion replay``.
"""

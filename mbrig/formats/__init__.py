"""The on-disk formats, one owner module each, below every package that uses them:
``session`` (the session folder: session.json, journal.jsonl, meta.json), ``rigfile``
(rig.json), ``rectified`` (the rectified set and its depth codec) and ``board`` (board.toml).
This layer imports nothing of mbrig's but ``mbrig.errors`` and ``mbrig.fileio``."""

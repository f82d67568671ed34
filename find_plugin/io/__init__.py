"""File machinery every writer of the package shares: one job per module, standard library and
numpy only (no other layer of find_plugin).

- :mod:`.output_lock`: one writer per output (an exclusive ``flock`` on ``<output>.lock``, held
  for a run's lifetime, naming its holder; stale-safe: the kernel drops a killed run's lock);
- :mod:`.checked`: every write checked: :class:`~.checked.WriteFailed` names the file and the
  rows safely on disk; rows appended and flushed one by one (a failed one is cut back off);
  side files written whole or not at all (:func:`~.checked.write_atomic`);
- :mod:`.map_stream`: a coarse map streamed to disk row by row (bounded memory).
"""

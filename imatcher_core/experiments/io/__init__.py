"""What a run writes, safely: atomic files, folder locks, the run folder and its log, checkpoints.

* :mod:`.atomic`: atomic writes (a temporary file, fsync and a rename) and the disk-full check;
* :mod:`.folders`: one run per folder (its lock) and the earlier outputs moved aside;
* :mod:`.rundir`: the run folder (``config.json``, ``metrics.jsonl`` reconciled on resume, ``model.pt``);
* :mod:`.checkpoint`: resumable checkpoints with a SHA-256 digest, loaded with ``weights_only=True``.
"""

"""The experiment runner: training, A/B comparison, evaluation, reports, benchmarks and the ``imatcher`` command.

Built on the library (:mod:`imatcher_core`) and the adapters, which it finds through
:mod:`.registry`; nothing in the library imports this package.

Training (``imatcher train``, :mod:`.train` re-exports all of it): :mod:`.config` (what a run is, the
adapters' presets), :mod:`.build` (the model), :mod:`.loop` (the training loop), :mod:`.rundir` (the run
folder and its log), :mod:`.checkpoint` (resumable checkpoints), :mod:`.train_args` (the command line),
:mod:`.distributed` (several processes). Then :mod:`.compare` (the A/B), :mod:`.evaluate`, :mod:`.report`,
:mod:`.bench`, :mod:`.datasets` and :mod:`.cli` (the ``imatcher`` command).
"""

"""The experiment runner: training, A/B comparison, evaluation, reports, benchmarks and the ``imatcher`` command.

Built on the library (:mod:`imatcher_core`) and the adapters, which it finds through
:mod:`.registry`; nothing in the library imports this package.
"""

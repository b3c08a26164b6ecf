"""What a comparison reports: paired statistics over pairs and seeds, markdown tables and plots.

* :mod:`.report`: the metrics' table, the paired bootstrap and its verdict, the seed summaries and the figures.
"""

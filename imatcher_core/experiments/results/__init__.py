"""What a comparison reports: paired statistics over pairs and seeds, markdown tables and plots.

* :mod:`.stats`: the paired bootstrap over pairs and seeds, its verdict, the summaries over seeds;
* :mod:`.tables`: the markdown tables (the metrics with the paper's "Improvement (%)" rows, the paired
  differences; one seed or several);
* :mod:`.plots`: the figures (IR vs correspondences, cumulative errors, registration pictures), drawn
  headless and saved atomically.
"""

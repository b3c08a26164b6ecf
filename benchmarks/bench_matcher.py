"""IMatcher against the Sinkhorn layers: same as ``imatcher bench`` (see imatcher_core/experiments/bench/matcher.py).

    python benchmarks/bench_matcher.py --quick
    python benchmarks/bench_matcher.py --sizes 768 --dims 256 --batches 1 --iters 100 --repeats 7
"""

import argparse
import sys

from imatcher_core.experiments.bench import matcher as bench

if __name__ == "__main__":
    parser = argparse.ArgumentParser(description=__doc__)
    bench.add_arguments(parser)
    sys.exit(bench.run(parser.parse_args()))

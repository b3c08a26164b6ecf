#!/usr/bin/env bash
# The quick A/B runs of the README: Sinkhorn vs iMatcher inside DCP and RPMNet on the built-in
# synthetic TUD-L-style set (generated once into ~/.cache/imatcher). CPU only, minutes each.
# --threads 1 avoids OpenMP oversubscription on a shared machine; drop it on a dedicated one.
set -euo pipefail
out=${1:-runs}
for adapter in dcp rpmnet; do
  /usr/bin/env time -p imatcher compare --adapter "$adapter" --quick --threads 1 --out "$out/compare-$adapter-quick"
done

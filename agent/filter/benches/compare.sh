#!/bin/bash
# The filter-step bench of an older revision beside this working tree's, on a machine whose speed
# drifts: each benchmark run by the old binary, then the new one, then the numpy filter (when
# $PYTHON, default python3, has numpy), ROUNDS times; prints every estimate and the medians.
#
#   agent/filter/benches/compare.sh OLD_REV [ROUNDS]
#
# OLD_REV is built in a git worktree under target/compare-OLD_REV (its own target directory).
set -euo pipefail
old_rev=${1:?usage: compare.sh OLD_REV [ROUNDS]}
rounds=${2:-3}
root=$(git rev-parse --show-toplevel)
cd "$root"
work="$root/target/compare-$old_rev"
mkdir -p "$work"

bench_binary() { # the bench executable cargo reports building, from the directory given
  (cd "$1" && CARGO_TARGET_DIR="$2" cargo bench -p coloc-filter --bench filter_step --no-run 2>&1) |
    sed -n 's/.*Executable benches\/filter_step.rs (\(.*\))/\1/p' | tail -1
}

if [ ! -d "$work/tree" ]; then
  git worktree add --detach "$work/tree" "$old_rev" >/dev/null
fi
echo "building $old_rev and the working tree ..." >&2
old=$(bench_binary "$work/tree" "$work/target")
new=$(bench_binary "$root" "$root/target")
case $old in /*) ;; *) old="$work/tree/$old" ;; esac
case $new in /*) ;; *) new="$root/$new" ;; esac
mkdir -p "$work/run-old" "$work/run-new"
numpy=$("${PYTHON:-python3}" -c 'import numpy' 2>/dev/null && echo yes || echo no)

results="$work/results.txt"
: >"$results"
for round in $(seq "$rounds"); do
  for b in rss/tick/10000 rss/tick/1000 rss/tick-no-lost-track/10000 pdr-map/tick/10000 pdr-map/tick/1000; do
    for side in old new; do
      bin=$old
      [ "$side" = new ] && bin=$new
      # criterion's middle estimate, in µs
      t=$(cd "$work/run-$side" && "$bin" --bench "^filter_step/$b\$" 2>&1 |
        grep -A1 "^filter_step/$b\$" | awk '/time:/ {v = $4; u = $5; if (u == "ms") v *= 1000; if (u == "ns") v /= 1000; print v}')
      echo "$b $side $round $t" | tee -a "$results"
    done
    particles=${b##*/}
    if [ "$numpy" = yes ] && [ "${b%%/*}" = rss ] && [ "$b" != rss/tick-no-lost-track/10000 ]; then
      t=$(OMP_NUM_THREADS=1 "${PYTHON:-python3}" agent/filter/benches/numpy_filter.py "$particles" 400 |
        sed -n 's/.*median tick \([0-9.]*\) ms.*/\1/p' | awk '{print $1 * 1000}')
      echo "$b numpy $round $t" | tee -a "$results"
    fi
  done
done

echo "medians (µs) over $rounds rounds:"
for key in $(awk '{print $1 "@" $2}' "$results" | sort -u); do
  n=$(grep -c "^${key%@*} ${key#*@} " "$results")
  median=$(grep "^${key%@*} ${key#*@} " "$results" | awk '{print $4}' | sort -g | sed -n "$(((n + 1) / 2))p")
  printf '%-32s %-6s %10s\n' "${key%@*}" "${key#*@}" "$median"
done

#!/usr/bin/env bash
# Mutation testing of core modules against their fast tests (cosmic-ray; slow, so not part of make test or CI).
# Each benchmarks/mutation/*.toml names a module and the tests that should kill its mutants. The run happens in a
# clone of HEAD under runs/mutation/src whose greenhouse_vision/ links to the clone's own folders, so mutants are
# never applied to your working tree and the clone's (mutated) files are the ones imported.
set -euo pipefail
root=$(cd "$(dirname "$0")/.." && pwd)
py="$root/.venv/bin/python"
"$py" -m pip install --quiet 'cosmic-ray>=8.9'
work=$(realpath -m "${MUTATION_WORK:-$root/runs/mutation}")  # another folder lets two runs share the machine (one core each)
# One thread per test process: two runs side by side with torch's default threads spin against each other (5-100x).
export OMP_NUM_THREADS="${OMP_NUM_THREADS:-1}" MKL_NUM_THREADS="${MKL_NUM_THREADS:-1}"
# MUTATION_RESUME=1 goes on with a stopped run (same clone, same commit; its pending mutants only)
resume="${MUTATION_RESUME:-0}"
if [[ $resume == 1 && -d $work/src ]]; then
  git -C "$work/src" checkout --quiet -- .  # a run stopped mid-mutant leaves that mutant in the file
  cd "$work/src"
else
  resume=0
  rm -rf "$work/src"
  mkdir -p "$work"
  git clone --quiet "$root" "$work/src"
  cd "$work/src"
  for folder in models datasets trainers export configs; do ln -s "../$folder" "greenhouse_vision/$folder"; done
fi
for config in "$root"/benchmarks/mutation/${MODULES:-*}.toml; do
  name=$(basename "$config" .toml)
  sed "s|\.venv/bin/python|$py|" "$config" > "$work/$name.toml"
  if [[ $resume == 0 || ! -f $work/$name.sqlite ]]; then
    rm -f "$work/$name.sqlite"
    "$root/.venv/bin/cosmic-ray" init "$work/$name.toml" "$work/$name.sqlite"
    # a config's [cosmic-ray.filters.line-filter] keeps the lines it names (e.g. one part of a big module)
    if grep -q "line-filter" "$config"; then "$root/.venv/bin/cr-filter-lines" --config "$work/$name.toml" "$work/$name.sqlite"; fi
    # MUTATION_SAMPLE=K: a seeded uniform sample of K mutants (big modules; the score is then an estimate)
    if [[ -n ${MUTATION_SAMPLE:-} ]]; then "$py" "$root/scripts/mutation_sample.py" "$work/$name.sqlite" "$MUTATION_SAMPLE"; fi
  fi
  "$root/.venv/bin/cosmic-ray" exec "$work/$name.toml" "$work/$name.sqlite"
  echo "== $name"
  "$root/.venv/bin/cr-report" "$work/$name.sqlite" | tail -3
  "$py" "$root/scripts/mutation_sample.py" "$work/$name.sqlite" --report
done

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
rm -rf "$work/src"
mkdir -p "$work"
git clone --quiet "$root" "$work/src"
cd "$work/src"
for folder in models datasets trainers export configs; do ln -s "../$folder" "greenhouse_vision/$folder"; done
for config in "$root"/benchmarks/mutation/${MODULES:-*}.toml; do
  name=$(basename "$config" .toml)
  sed "s|\.venv/bin/python|$py|" "$config" > "$work/$name.toml"
  rm -f "$work/$name.sqlite"
  "$root/.venv/bin/cosmic-ray" init "$work/$name.toml" "$work/$name.sqlite"
  "$root/.venv/bin/cosmic-ray" exec "$work/$name.toml" "$work/$name.sqlite"
  echo "== $name"
  "$root/.venv/bin/cr-report" "$work/$name.sqlite" | tail -3
done

#!/usr/bin/env bash
# A new user's first minutes: a clean clone, an empty HOME (no pip, anny, warp or freecloth cache), the README's
# `make demo`, timed in its parts (install; first `freecloth preprocess subject demo-skirt`; `cutmap --viz`).
# Prints the wall-clock figures and what pip fetched over the network (its HTTP cache, which starts empty) versus
# took from this machine's local wheel folders (find-links / file:// indexes: never cached by pip).
# Run: bash benchmarks/fresh_machine.sh [REPO] [TARGET]   (REPO: a git repo or path, default this checkout's HEAD;
# TARGET: the make target run after `make install-demo`, default demo; `test` times the suite from the same state)
set -euo pipefail
repo=${1:-$(git -C "$(dirname "$0")/.." rev-parse --show-toplevel)}
target=${2:-demo}
work=$(mktemp -d /tmp/freecloth-fresh.XXXXXX)
trap 'rm -rf "$work"' EXIT
mkdir "$work/home"
export HOME="$work/home"
unset FREECLOTH_CACHE ANNY_CACHE_DIR XDG_CACHE_HOME PIP_CACHE_DIR WARP_CACHE_PATH
git clone -q "$repo" "$work/src"
cd "$work/src"
echo "commit $(git rev-parse --short HEAD), $(nproc) cores, load $(cut -d' ' -f1-3 /proc/loadavg)"
now() { date +%s.%N; }
secs() { awk "BEGIN { printf \"%7.1f s\", $2 - $1 }"; }
t0=$(now)
# the install step of `make demo` (older checkouts have only `install`)
if grep -q '^install-demo:' Makefile; then step=install-demo; else step=install; fi
make "$step" >"$work/install.log" 2>&1 || { tail -30 "$work/install.log"; exit 1; }
t1=$(now)
echo "install (make $step)$(printf '%*s' $((17 - ${#step})) '')$(secs "$t0" "$t1")   ($(grep -ci 'warning' "$work/install.log" || true) lines with 'warning')"
(grep -i 'warning' "$work/install.log" || true) | head -5 | sed 's/^/    /'
.venv/bin/freecloth preprocess subject demo-skirt >"$work/preprocess.log" 2>&1 || { tail -30 "$work/preprocess.log"; exit 1; }
t2=$(now)
grep -E '^  [a-z]+ +(ran|cached)' "$work/preprocess.log" || true
echo "first preprocess demo-skirt       $(secs "$t1" "$t2")"
if [ "$target" = demo ]; then
  .venv/bin/freecloth cutmap demo-skirt --viz >"$work/target.log" 2>&1 || { tail -30 "$work/target.log"; exit 1; }
  t3=$(now)
  echo "cutmap --viz                      $(secs "$t2" "$t3")"
  echo "make demo in all                  $(secs "$t0" "$t3")"
else
  make "$target" >"$work/target.log" 2>&1 || { tail -30 "$work/target.log"; exit 1; }
  t3=$(now)
  tail -3 "$work/target.log"
  echo "make $target$(printf '%*s' $((29 - ${#target})) '')$(secs "$t2" "$t3")"
fi
http=$( (du -sm "$HOME/.cache/pip/http-v2" 2>/dev/null || true) | cut -f1)
built=$( (find "$HOME/.cache/pip/wheels" -name '*.whl' 2>/dev/null || true) | wc -l)
echo "pip: ${http:-0} MB fetched over the network (its HTTP cache), $built wheels built from sdists"

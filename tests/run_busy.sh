#!/bin/sh
# Run a pytest selection with every core kept busy (see tests/harness/load.py), e.g.
#   tests/run_busy.sh --repeat 2 -- -q tests/
# Uses the repository's .venv when there is one.
here=$(dirname "$0")
py="$here/../.venv/bin/python"
[ -x "$py" ] || py=python3
exec "$py" "$here/harness/load.py" "$@"

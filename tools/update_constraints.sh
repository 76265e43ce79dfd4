#!/usr/bin/env bash
# Re-resolve every dependency of the project in a fresh virtual environment and write constraints.txt from it.
# Then regenerate what the pins decide: the README's quickstart table and the pinned losses of tests/test_quickstart.py.
set -euo pipefail
cd "$(dirname "$0")/.."
env_dir=$(mktemp -d)
python3 -m venv "$env_dir"
"$env_dir/bin/python" -m pip install -q --upgrade pip
"$env_dir/bin/python" -m pip install -q -e '.[test]'
{
  sed -n '1,/^# Regenerate/p' constraints.txt
  "$env_dir/bin/python" -m pip freeze --exclude-editable
} > constraints.txt.new
mv constraints.txt.new constraints.txt
rm -rf "$env_dir"
echo "wrote constraints.txt ($(grep -vc '^#' constraints.txt) pins)"

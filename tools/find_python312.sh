#!/usr/bin/env bash
# Print the path of the first interpreter that really runs as CPython 3.12
# (the ROS 2 Jazzy wheels need exactly 3.12). A candidate counts only if it runs:
# a pyenv shim may exist and still fail.
set -u
candidates=(python3.12)
roots=()
if command -v pyenv >/dev/null 2>&1; then
    roots+=("$(pyenv root 2>/dev/null || true)")
fi
roots+=("${PYENV_ROOT:-}" "$HOME/.pyenv")  # also when pyenv itself is not on PATH
for root in "${roots[@]}"; do
    [ -n "$root" ] || continue
    for p in "$root"/versions/3.12*/bin/python3.12; do
        [ -x "$p" ] && candidates+=("$p")
    done
done
candidates+=(python3 python)
for c in "${candidates[@]}"; do
    if out=$("$c" -c 'import sys; print(sys.executable if sys.version_info[:2] == (3, 12) else "")' 2>/dev/null) && [ -n "$out" ]; then
        echo "$out"
        exit 0
    fi
done
echo "error: no working Python 3.12 found (tried: ${candidates[*]})." >&2
echo "ROS 2 Jazzy wheels need CPython 3.12: install it (Ubuntu 24.04: python3, python3-venv) or pyenv 3.12." >&2
exit 1

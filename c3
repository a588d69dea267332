#!/usr/bin/env bash
# Project entry point for a fresh machine: sets up the environment (quick when already
# done), then runs one of:
#   ./c3 demo [ARGS]   the main job: replay the bundled sample recording through the node
#                      suite with the shipped model and print what it measured
#   ./c3 test [ARGS]   the default test suite (pytest; extra ARGS go to pytest)
#   ./c3 shell         a shell with the environment active
#   ./c3 ARGS...       any other `c3jepa` sub-command, e.g. ./c3 bench mpc --json out.json
set -euo pipefail
root=$(cd "$(dirname "$0")" && pwd)
bash "$root/tools/setup.sh"
# shellcheck source=tools/env.sh
source "$root/tools/env.sh"
cd "$root"
case "${1:-}" in
  test) shift; exec python -m pytest "$@" ;;
  shell) exec bash --rcfile <(echo "source '$root/tools/env.sh'; PS1='(c3jepa) \w\$ '") ;;
  "") exec c3jepa --help ;;
  *) exec c3jepa "$@" ;;
esac

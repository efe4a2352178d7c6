# Shared by scripts/ladder.sh and scripts/ablations.sh (sourced, not run).
stage() {  # stage NAME CMD...: run and print its wall time
  local name=$1; shift
  local t0=$(date +%s)
  echo "== $name"
  "$@"
  echo "   $name: $(( $(date +%s) - t0 )) s"
}

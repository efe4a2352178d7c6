# Shared by the scripts (sourced, not run).
stage() {  # stage NAME CMD...: run and print its wall time
  local name=$1; shift
  local t0=$(date +%s)
  echo "== $name"
  "$@"
  echo "   $name: $(( $(date +%s) - t0 )) s"
}
stale_lock() {  # stale_lock DIR: true when the lock's lane is gone (its pid dead, or no pid after a minute)
  local d=$1
  [ -d "$d" ] || return 1
  if [ -f "$d/pid" ]; then ! kill -0 "$(cat "$d/pid")" 2>/dev/null; else [ -n "$(find "$d" -maxdepth 0 -mmin +1)" ]; fi
}

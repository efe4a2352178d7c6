# Shared by the scripts (sourced, not run).
stage() {  # stage NAME CMD...: run and print its wall time
  local name=$1; shift
  local t0=$(date +%s)
  echo "== $name"
  "$@"
  echo "   $name: $(( $(date +%s) - t0 )) s"
}
# Lanes share cells through kernel locks (flock(1)) on a file beside each run: the kernel lets a lock go
# when the last process holding it ends, so a lane that was killed or whose session ended holds nothing
# and no lock is ever stale (a lock directory with a pid in it was: pids are reused after a restart).
# The stages a lane runs inherit its lock, so a kf-train that outlives its shell still holds its cell.
# One lock at a time per shell, in LOCK_FD; a lock directory the earlier scripts left is replaced.
_lock_fd() {
  if [ -d "$1" ]; then rm -rf "$1"; fi
  exec {LOCK_FD}>>"$1"
}
take_lock() {  # take_lock FILE: hold FILE's lock until drop_lock (or the lane ends); false at once if a lane holds it
  _lock_fd "$1" || return 1
  if ! flock -n "$LOCK_FD"; then exec {LOCK_FD}>&-; LOCK_FD=; return 1; fi
}
wait_lock() {  # wait_lock FILE: take_lock, waiting for the lane that holds it
  _lock_fd "$1" || return 1
  flock "$LOCK_FD"
}
drop_lock() {
  if [ -n "${LOCK_FD:-}" ]; then exec {LOCK_FD}>&-; LOCK_FD=; fi
}

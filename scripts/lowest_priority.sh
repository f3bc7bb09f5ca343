# Sourced first by each queue script (`. "$(dirname "$0")/lowest_priority.sh"`, before any cd): the queue's jobs
# run at the lowest priority. With the kernel's autogroups, nice acts only between the processes of one session,
# so a queue lowers its whole session's group (/proc/self/autogroup). Started from a shell that does not give it
# a session of its own (a terminal, an agent's tool shell), it first moves to a new session, so that the caller
# and whatever the caller starts later keep their priority; an interrupt or a kill of it still stops the queue.
# Queues started by a queue (LMAP_QUEUE_SESSION) stay in its session.
if [ -z "${LMAP_QUEUE_SESSION:-}" ] && [ "$(ps -o sid= -p $$ | tr -d ' ')" != "$$" ]; then
  LMAP_QUEUE_SESSION=1 setsid bash "$0" "$@" &
  queue=$!
  trap 'kill -- -"$queue" 2>/dev/null' INT TERM HUP
  status=0
  wait "$queue" || status=$?
  exit "$status"
fi
export LMAP_QUEUE_SESSION=1
echo 19 > /proc/self/autogroup 2>/dev/null || true
renice -n 19 $$ > /dev/null

normal_priority() { # COMMAND...: back at normal priority, in a session (an autogroup) of its own; for work whose
  # budget is wall-clock (evaluations, the frontier)
  setsid -w nice -n -19 "$@"
}

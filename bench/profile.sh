#!/usr/bin/env bash
# Profile one node of a live realtime run with py-spy: where its CPU goes, per function.
#
#   bench/profile.sh NODE [SECONDS] [SCENARIO] [forcerig run options...]
#     NODE      plant | sensor | controller | bus | orchestrator
#     SECONDS   how long to sample, after 2 s of warm-up (default 5)
#     SCENARIO  default scenarios/demo.toml (its base case), realtime
#
# Writes runs/profile-NODE.txt (py-spy's raw folded stacks) and prints the functions with
# the largest share of the samples (inclusive). The run is this script's own child and
# is stopped by PID at the end, whatever happens. py-spy comes with the dev extra
# (pip install -e '.[test]'); it needs ptrace (root, or kernel.yama.ptrace_scope = 0).
set -euo pipefail
cd "$(dirname "$0")/.."
node=${1:?usage: bench/profile.sh NODE [SECONDS] [SCENARIO] [options...]}
secs=${2:-5}
scen=${3:-scenarios/demo.toml}
shift $(( $# < 3 ? $# : 3 ))
case "$node" in plant|sensor|controller|bus|orchestrator) ;;
    *) echo "NODE must be one of plant, sensor, controller, bus, orchestrator" >&2; exit 2 ;;
esac
PY=.venv/bin/python
SPY=.venv/bin/py-spy
[ -x "$SPY" ] || { echo "no $SPY: run ./dev setup (py-spy is in the test extra)" >&2; exit 1; }
mkdir -p runs
out=runs/profile-$node.txt
log=$(mktemp -d)
# the scenario's base case only (its [variants.*] tables would run one after the other)
awk '/^\[variants/{skip=1} /^\[/{if ($0 !~ /^\[variants/) skip=0} !skip' "$scen" > "$log/scen.toml"
"$PY" -m rig.cli run "$log/scen.toml" --clock realtime --set "run.duration=$((secs + 6))" \
    --out "$log/run.mcap" --no-progress "$@" > "$log/run.out" 2>&1 &
run=$!
cleanup() { kill -INT "$run" 2>/dev/null || true; wait "$run" 2>/dev/null || true; rm -rf "$log"; }
trap cleanup EXIT
for _ in $(seq 1 600); do grep -q "all nodes ready" "$log/run.out" 2>/dev/null && break; sleep 0.1; done
grep -q "all nodes ready" "$log/run.out" || { echo "the run did not start:"; tail "$log/run.out"; exit 1; }
sleep 2
# the node's PID: a child (or grandchild) of our run, found by walking /proc from $run
pid=$("$PY" - "$run" "$node" <<'PYEOF'
import os, sys
root, node = int(sys.argv[1]), sys.argv[2]
kids = {}
for d in filter(str.isdigit, os.listdir("/proc")):
    try:
        ppid = int(open(f"/proc/{d}/stat").read().rsplit(")", 1)[1].split()[1])
        kids.setdefault(ppid, []).append(int(d))
    except OSError:
        pass
want = {"bus": "bus.busproc", "orchestrator": None}.get(node, f"node {node}")
todo = [root]
while todo:
    p = todo.pop()
    cmd = open(f"/proc/{p}/cmdline").read().replace("\0", " ")
    if (want is None and p == root) or (want and want in cmd):
        print(p)
        break
    todo += kids.get(p, [])
PYEOF
)
[ -n "$pid" ] || { echo "no $node process in the run" >&2; exit 1; }
echo "profiling $node (pid $pid) for $secs s"
"$SPY" record -p "$pid" -d "$secs" -r 250 -f raw -o "$out" --nonblocking >/dev/null 2>&1
"$PY" - "$out" <<'PYEOF'
import collections, sys
total, incl = 0, collections.Counter()
for line in open(sys.argv[1]):
    stack, _, n = line.rstrip().rpartition(" ")
    total += int(n)
    for frame in set(stack.split(";")):
        incl[frame] += int(n)
print(f"{total} samples (active threads only); inclusive share of the top functions:")
for frame, n in incl.most_common(30):
    if not frame.startswith(("Thread.", "_bootstrap", "<module>", "_run_")):
        print(f"  {n / max(total, 1):6.1%}  {frame[:120]}")
print(f"raw folded stacks: {sys.argv[1]}")
PYEOF

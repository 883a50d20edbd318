#!/usr/bin/env bash
# Profile one process of a live realtime run: where its CPU goes, per function.
#
#   bench/profile.sh NODE [SECONDS] [SCENARIO] [forcerig run options...]
#     NODE      plant | sensor | controller   (cProfile of the node's loop thread, CPU time)
#               bus | orchestrator            (py-spy, sampled from outside)
#     SECONDS   length of the run, s (default 8)
#     SCENARIO  default scenarios/demo.toml (its base case), realtime
#
# For a node, the run sets FORCERIG_PROFILE_DIR: the node runs its loop under cProfile
# with time.thread_time as the clock (CPU of that thread only: blocking waits cost
# nothing), writes runs/profile-NODE.prof when the run ends, and the top functions by
# own CPU time are printed. cProfile's overhead inflates every figure about 2x; read the
# shares. For bus/orchestrator, py-spy (the test extra) samples the process for SECONDS-4 s
# into runs/profile-NODE.txt (raw folded stacks; py-spy needs ptrace: root, or
# kernel.yama.ptrace_scope = 0). The run is this script's own child, stopped by PID.
# PROFILE_OUT=DIR writes the profile there instead of runs/ (relative: to the repository).
set -euo pipefail
cd "$(dirname "$0")/.."
node=${1:?usage: bench/profile.sh NODE [SECONDS] [SCENARIO] [options...]}
secs=${2:-8}
scen=${3:-scenarios/demo.toml}
shift $(( $# < 3 ? $# : 3 ))
case "$node" in plant|sensor|controller|bus|orchestrator) ;;
    *) echo "NODE must be one of plant, sensor, controller, bus, orchestrator" >&2; exit 2 ;;
esac
PY=.venv/bin/python
out=${PROFILE_OUT:-runs}
mkdir -p "$out"
tmp=$(mktemp -d)
run=""
cleanup() {
    if [ -n "$run" ]; then kill -INT "$run" 2>/dev/null || true; wait "$run" 2>/dev/null || true; fi
    rm -rf "$tmp"
}
trap cleanup EXIT
# the scenario's base case only (its [variants.*] tables would run one after the other)
awk '/^\[variants/{skip=1} /^\[/{if ($0 !~ /^\[variants/) skip=0} !skip' "$scen" > "$tmp/scen.toml"
FORCERIG_PROFILE_DIR="$tmp" "$PY" -m forcerig.rig.cli run "$tmp/scen.toml" --clock realtime \
    --set "run.duration=$secs" --out "$tmp/run.mcap" --no-progress "$@" > "$tmp/run.out" 2>&1 &
run=$!
case "$node" in
plant|sensor|controller)
    wait "$run" || true
    run=""
    [ -f "$tmp/$node.prof" ] || { echo "no profile from $node:"; tail "$tmp/run.out"; exit 1; }
    cp "$tmp/$node.prof" "$out/profile-$node.prof"
    "$PY" - "$out/profile-$node.prof" <<'PYEOF'
import pstats, sys
st = pstats.Stats(sys.argv[1])
print(f"{sys.argv[1]}: {st.total_tt:.2f} s of the loop thread's CPU (cProfile, ~2x inflated)")
st.sort_stats("tottime").print_stats(25)
PYEOF
    ;;
*)
    SPY=.venv/bin/py-spy
    [ -x "$SPY" ] || { echo "no $SPY: run ./dev setup (py-spy is in the test extra)" >&2; exit 1; }
    for _ in $(seq 1 600); do grep -q "all nodes ready" "$tmp/run.out" && break; sleep 0.1; done
    sleep 2
    pid=$run  # the orchestrator is our child; the bus process is its child
    if [ "$node" = bus ]; then
        # the orchestrator's children by their parent PID in /proc/*/stat (task/*/children
        # is per thread and, as the kernel's docs say, not reliable: CI once found none),
        # looked for up to 5 s while the run goes on
        pid=""
        for _ in $(seq 1 50); do
            for d in /proc/[0-9]*; do
                read -r stat 2>/dev/null < "$d/stat" || continue
                f=(${stat##*) })  # the fields after "(comm) ": state, ppid, ...
                [ "${f[1]:-}" = "$run" ] && grep -q "bus.busproc" "$d/cmdline" 2>/dev/null \
                    && pid=${d#/proc/}
            done
            [ -n "$pid" ] || ! kill -0 "$run" 2>/dev/null && break
            sleep 0.1
        done
        # not there (the run is over already, on a slow machine): say so, never sample
        # another process under the bus's name
        if [ -z "$pid" ]; then
            if kill -0 "$run" 2>/dev/null; then
                echo "no bus process under the run (pid $run) after 5 s of looking" >&2
            else
                echo "no bus process: the run (pid $run) ended before the sample; give more" \
                     "SECONDS" >&2
            fi
            tail "$tmp/run.out" >&2
            exit 1
        fi
    fi
    # the bus process is idle but for the CAN hub's members' list (the rig's buses send
    # each other their frames): its idle stacks too, or a short sample may hold none
    idle=()
    [ "$node" = bus ] && idle=(--idle)
    "$SPY" record -p "$pid" -d $(( secs > 5 ? secs - 4 : 1 )) -r 250 -f raw "${idle[@]}" \
        -o "$out/profile-$node.txt" --nonblocking > /dev/null 2>&1
    echo "py-spy raw folded stacks of $node (pid $pid): $out/profile-$node.txt"
    ;;
esac

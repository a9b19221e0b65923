#!/usr/bin/env bash
# The RFM system across several network namespaces used as hosts (Linux, root or CAP_NET_ADMIN).
#
#   deploy/netns/run.sh up   [--id ID] [--vehicle-hosts N] [--subnet A.B.C]
#   deploy/netns/run.sh run  [--id ID] [--vehicle-hosts N] [--subnet A.B.C] [--duration S] [--rate HZ]
#                            [--vehicles a,b,...] [--port P] [--results DIR]
#   deploy/netns/run.sh down --id ID
#
# Hosts (one network namespace each, names prefixed with the run id so parallel runs never
# collide): rfm-ID-core (the RFM server as a zenoh router, deploy/zenoh/router.json5, listening on
# A.B.C.1), rfm-ID-veh1..N (vehicles, zenoh clients, deploy/zenoh/client.json5, to A.B.C.1),
# rfm-ID-view (error monitor + rerun display saving an .rrd). Each host has one veth device
# rID-<host> whose peer pID-<host> is a port of the bridge bID inside a switch namespace
# rfm-ID-sw. Every device is created directly inside these namespaces: nothing is added to, or
# changed in, the namespace this script is called from, and the hosts have only their /24
# connected route (no default route), so no traffic leaves them. Default subnet 10.77.0.0/24
# (private; each run has its own network stacks, so parallel runs may use the same one).
#
# `run` = up + the system + wait for its end + collect + down; a trap tears everything down on
# any exit (Ctrl-C once: vehicles stop early and everything ends cleanly; twice: at once).
# Results (git-ignored): results/netns/ID/{summary.json, display.json, recording.rrd, logs/,
# network.txt, connections.txt, procs.tsv}; results/netns/latest points at the last run.
# Exit codes: 0 ok, 1 a process failed or the run did not finish, 2 usage, 4 namespaces
# unavailable (no `ip`, not root / no CAP_NET_ADMIN, no veth/bridge support).
set -euo pipefail

HERE="$(cd "$(dirname "${BASH_SOURCE[0]}")" && pwd)"
REPO="$(cd "$HERE/../.." && pwd)"

CMD="${1:-}"
[[ $# -gt 0 ]] && shift
ID="${RFM_NETNS_ID:-}"
VEH_HOSTS=2
SUBNET=10.77.0
DURATION=20
RATE=20
VEHICLES=""
PORT=7447
RESULTS=""

usage() { sed -n '2,7p' "$0" | sed 's/^# \{0,1\}//'; }
die() { echo "[netns] error: $1" >&2; exit "${2:-1}"; }
say() { echo "[netns] $*"; }

while [[ $# -gt 0 ]]; do
  case "$1" in
    --id) ID="$2"; shift 2 ;;
    --vehicle-hosts) VEH_HOSTS="$2"; shift 2 ;;
    --subnet) SUBNET="$2"; shift 2 ;;
    --duration) DURATION="$2"; shift 2 ;;
    --rate) RATE="$2"; shift 2 ;;
    --vehicles) VEHICLES="$2"; shift 2 ;;
    --port) PORT="$2"; shift 2 ;;
    --results) RESULTS="$2"; shift 2 ;;
    -h|--help) usage; exit 0 ;;
    *) usage >&2; die "unknown option $1" 2 ;;
  esac
done

case "$CMD" in up|run|down) ;; -h|--help|help) usage; exit 0 ;; *) usage >&2; exit 2 ;; esac

# ---------------------------------------------------------------- checks
[[ "$VEH_HOSTS" =~ ^[1-9][0-9]?$ ]] || die "--vehicle-hosts must be 1..99" 2
[[ "$SUBNET" =~ ^(10\.[0-9]{1,3}\.[0-9]{1,3}|192\.168\.[0-9]{1,3}|172\.(1[6-9]|2[0-9]|3[01])\.[0-9]{1,3})$ ]] \
  || die "--subnet must be the first three octets of a private /24 (10.x.y, 172.16-31.y, 192.168.y)" 2
[[ "$PORT" =~ ^[0-9]{1,5}$ ]] && ((PORT >= 1 && PORT <= 65535)) || die "--port must be 1..65535" 2
if [[ -z "$ID" ]]; then
  if [[ "$CMD" == down ]]; then
    found="$(ip netns list 2>/dev/null | awk '{print $1}' | sed -n 's/^rfm-\([0-9a-z]*\)-sw$/\1/p' | sort -u | tr '\n' ' ')"
    die "down needs --id ID (run ids with namespaces now: ${found:-none})" 2
  fi
  ID="$(od -An -N3 -tx1 /dev/urandom | tr -d ' \n')"
fi
[[ "$ID" =~ ^[0-9a-z]{1,8}$ ]] || die "--id must be 1-8 characters [0-9a-z] (device names have 15 at most)" 2

command -v ip >/dev/null 2>&1 || die "network namespaces unavailable: the 'ip' command (iproute2) is not installed (apt-get install -y iproute2)" 4

NS_SW="rfm-$ID-sw"
BR="b$ID"
HOSTS=(core)
for ((k = 1; k <= VEH_HOSTS; k++)); do HOSTS+=("veh$k"); done
HOSTS+=(view)
ns() { echo "rfm-$ID-$1"; }
dev() { echo "r$ID-$1"; }       # the host's interface, inside rfm-ID-<host>
port_dev() { echo "p$ID-$1"; }  # its peer, a bridge port inside rfm-ID-sw
addr() {
  case "$1" in
    core) echo "$SUBNET.1" ;;
    view) echo "$SUBNET.2" ;;
    veh*) echo "$SUBNET.$((10 + ${1#veh}))" ;;
  esac
}
ns_exists() { ip netns list 2>/dev/null | awk '{print $1}' | grep -qx -- "$1"; }

# ---------------------------------------------------------------- up / down
unavailable() {
  local why="$1" err="$2"
  if [[ $EUID -ne 0 ]]; then why="$why (not root: network namespaces need root or CAP_NET_ADMIN + CAP_SYS_ADMIN)"; fi
  echo "[netns] network namespaces unavailable: $why: ${err:-no message}" >&2
  teardown quiet || true
  exit 4
}

up() {
  local h n err
  for n in "$NS_SW" $(for h in "${HOSTS[@]}"; do ns "$h"; done); do
    if ! ns_exists "$n"; then
      err="$(ip netns add "$n" 2>&1)" || unavailable "'ip netns add $n' failed" "$err"
    fi
  done
  if ! ip -n "$NS_SW" link show dev "$BR" >/dev/null 2>&1; then
    err="$(ip -n "$NS_SW" link add name "$BR" type bridge 2>&1)" || unavailable "cannot create a bridge" "$err"
  fi
  ip -n "$NS_SW" link set dev "$BR" up
  for h in "${HOSTS[@]}"; do
    n="$(ns "$h")"
    ip -n "$n" link set lo up
    if ! ip -n "$n" link show dev "$(dev "$h")" >/dev/null 2>&1; then
      ip -n "$NS_SW" link del dev "$(port_dev "$h")" >/dev/null 2>&1 || true
      err="$(ip -n "$NS_SW" link add name "$(port_dev "$h")" type veth peer name "$(dev "$h")" netns "$n" 2>&1)" \
        || unavailable "cannot create a veth pair" "$err"
    fi
    ip -n "$NS_SW" link set dev "$(port_dev "$h")" master "$BR" up
    ip -n "$n" addr replace "$(addr "$h")/24" dev "$(dev "$h")"
    ip -n "$n" link set dev "$(dev "$h")" up
  done
  # the links are up once both ends have carrier (a deadline, no fixed sleep)
  local deadline=$((SECONDS + 10))
  for h in "${HOSTS[@]}"; do
    until ip -n "$(ns "$h")" link show dev "$(dev "$h")" 2>/dev/null | grep -q 'LOWER_UP'; do
      ((SECONDS < deadline)) || die "link $(dev "$h") in $(ns "$h") has no carrier after 10 s"
      sleep 0.05
    done
  done
}

show_network() {
  local h
  for h in "${HOSTS[@]}"; do
    printf '%-8s %-16s %-16s %s\n' "$h" "$(ns "$h")" "$(dev "$h")" "$(addr "$h")/24"
  done
}

teardown() {
  local quiet="${1:-}" n pids
  for n in $(ip netns list 2>/dev/null | awk '{print $1}' | grep -E "^rfm-$ID-" || true); do
    # only processes inside this run's own namespaces (a crashed earlier run with this id)
    pids="$(ip netns pids "$n" 2>/dev/null || true)"
    if [[ -n "$pids" ]]; then
      [[ -n "$quiet" ]] || say "ending processes left in $n: $pids"
      kill -TERM $pids 2>/dev/null || true
      local deadline=$((SECONDS + 5))
      while [[ -n "$(ip netns pids "$n" 2>/dev/null)" ]] && ((SECONDS < deadline)); do sleep 0.05; done
      pids="$(ip netns pids "$n" 2>/dev/null || true)"
      [[ -z "$pids" ]] || kill -KILL $pids 2>/dev/null || true
    fi
    ip netns del "$n" 2>/dev/null || true   # deleting a namespace deletes its veth ends and bridge
  done
  [[ -n "$quiet" ]] || say "torn down: no rfm-$ID-* namespace left"
}

case "$CMD" in
  up)
    trap 'rc=$?; if ((rc != 0)); then teardown quiet; fi; exit $rc' EXIT   # no half-built network
    up
    trap - EXIT
    say "run id $ID: switch $NS_SW (bridge $BR), hosts:"
    show_network
    say "run a program on a host: ip netns exec $(ns core) CMD ...;  remove: $0 down --id $ID"
    exit 0 ;;
  down)
    teardown
    exit 0 ;;
esac

# ---------------------------------------------------------------- run
PY="${RFM_PYTHON:-}"
if [[ -z "$PY" ]]; then
  if [[ -x "$REPO/.venv/bin/python" ]]; then PY="$REPO/.venv/bin/python"; else PY="$(command -v python3)"; fi
fi
DEFAULT_RESULTS=0
[[ -n "$RESULTS" ]] || { RESULTS="$REPO/results/netns/$ID"; DEFAULT_RESULTS=1; }
mkdir -p "$RESULTS/logs"
RESULTS="$(cd "$RESULTS" && pwd)"
LOGS="$RESULTS/logs"
rm -f "$LOGS"/*.log "$RESULTS"/{summary.json,monitor.json,display.json,recording.rrd,procs.tsv,connections.txt,network.txt,caller-netns.txt,server-snapshot.msgpack}
export PYTHONPATH="$REPO${PYTHONPATH:+:$PYTHONPATH}" PYTHONUNBUFFERED=1 CI=1

declare -A PID=() HOST_OF=() RC=()
ORDER=()
INTERRUPTED=0
T0=$SECONDS

alive() {  # running and not a zombie
  local st
  st="$(sed 's/^.*) //' "/proc/$1/stat" 2>/dev/null | cut -c1)" || return 1
  [[ -n "$st" && "$st" != Z ]]
}

start() {  # start NAME HOST ARGS...: ARGS run inside the host's namespace, output in logs/NAME.log
  local name="$1" host="$2"; shift 2
  setsid ip netns exec "$(ns "$host")" "$@" >"$LOGS/$name.log" 2>&1 </dev/null &
  PID[$name]=$!
  HOST_OF[$name]=$host
  ORDER+=("$name")
}

wait_log() {  # wait_log NAME NEEDLE SECONDS
  local deadline=$((SECONDS + $3))
  until grep -qF -- "$2" "$LOGS/$1.log" 2>/dev/null; do
    alive "${PID[$1]}" || { grep -qF -- "$2" "$LOGS/$1.log" 2>/dev/null && return 0; \
      die "$1 exited before '$2'; its log:
$(tail -n 30 "$LOGS/$1.log")"; }
    ((SECONDS < deadline)) || die "$1: '$2' not seen after $3 s; its log:
$(tail -n 30 "$LOGS/$1.log")"
    ((INTERRUPTED == 0)) || die "interrupted"
    sleep 0.05
  done
}

finish() {  # finish NAME SECONDS [SIGNAL]: wait for the exit (after SIGNAL if given), escalate past the deadline
  local name="$1" t="$2" sig="${3:-}" pid="${PID[$1]}" deadline
  [[ -n "${RC[$name]:-}" ]] && return 0
  [[ -z "$sig" ]] || kill "-$sig" "$pid" 2>/dev/null || true
  for next in TERM KILL; do
    deadline=$((SECONDS + t))
    while alive "$pid" && ((SECONDS < deadline)); do sleep 0.05; done
    alive "$pid" || break
    say "$name still running after $t s: SIG$next"
    kill "-$next" "$pid" 2>/dev/null || true
    t=5
  done
  local rc=0
  wait "$pid" || rc=$?
  RC[$name]=$rc
}

cleanup() {
  local rc=$? name
  trap - EXIT INT TERM
  for ((i = ${#ORDER[@]} - 1; i >= 0; i--)); do
    name="${ORDER[$i]}"
    [[ -n "${RC[$name]:-}" ]] || finish "$name" 10 INT
  done
  teardown
  exit "$rc"
}
on_signal() {
  if ((INTERRUPTED)); then say "interrupted again: stopping now"; exit 130; fi
  INTERRUPTED=1
  say "interrupted: stopping the vehicles early (Ctrl-C again stops at once)"
}
trap cleanup EXIT
trap on_signal INT TERM

teardown quiet          # leftovers of an earlier run with this id
up
show_network >"$RESULTS/network.txt"
for h in "${HOSTS[@]}"; do { echo "== $(ns "$h")"; ip -n "$(ns "$h")" -br addr; ip -n "$(ns "$h")" route; } >>"$RESULTS/network.txt"; done
((DEFAULT_RESULTS == 0)) || ln -sfn "$ID" "$REPO/results/netns/latest"

# vehicles: the demo's list (clients/programs/demo.py), spread over the vehicle hosts in turn, the
# Earth-relative ones at the demo network's epoch
mapfile -t VLINES < <("$PY" - "$VEHICLES" <<'EOF'
import sys
from clients.programs.demo import EARTH_VEHICLES, VEHICLES, demo_network
want = [v for v in sys.argv[1].split(",") if v]
known = {n for n, _ in VEHICLES}
bad = [v for v in want if v not in known]
if bad:
    sys.exit(f"unknown vehicle(s) {bad}; known: {sorted(known)}")
epoch = demo_network()[1]
for n, a in VEHICLES:
    if not want or n in want:
        print(" ".join([n, *a, *(["--t0", epoch] if epoch and n in EARTH_VEHICLES else [])]))
EOF
) || die "cannot read the vehicle list from clients/programs/demo.py" 2
N_VEH=${#VLINES[@]}
((N_VEH > 0)) || die "no vehicle chosen" 2
WALL="$("$PY" -c "import sys; print(f'{max(float(sys.argv[1]) - 3.0, 2.0):g}')" "$DURATION")"

CORE_EP="tcp/$(addr core):$PORT"
CLIENT=(--zenoh-config "$REPO/deploy/zenoh/client.json5" --endpoint "$CORE_EP")
say "run $ID: server (zenoh router) on $CORE_EP in $(ns core); $N_VEH vehicles on ${VEH_HOSTS} hosts; monitor + display in $(ns view); results in $RESULTS"

# the demo's network (the real ITRF93 Earth-fixed frame over its day), as rfm demo runs it
NET="$("$PY" -c "from clients.programs.demo import demo_network; print(demo_network()[0] or '')")"
if [[ -n "$NET" ]]; then say "$("$PY" -c "from clients.programs.demo import demo_network; print(demo_network()[2])")"; fi
start server core "$PY" -m rfm_server --zenoh-config "$REPO/deploy/zenoh/router.json5" --listen "$CORE_EP" \
  --snapshot "$RESULTS/server-snapshot.msgpack" --log-format json ${NET:+--network "$NET"}   # ready line read as JSON
wait_log server '"event": "ready"' 40

start monitor view "$PY" -m clients.programs.cli monitor "${CLIENT[@]}" --exit-when-done "$N_VEH" \
  --summary "$RESULTS/monitor.json" --table-every 0
start display view "$PY" -m clients.programs.cli display "${CLIENT[@]}" --exit-when-done "$N_VEH" \
  --save "$RESULTS/recording.rrd" --view helio=sun:AU --view earth=earth:km:50000 --summary "$RESULTS/display.json"
wait_log monitor "[monitor] ready" 60
wait_log display "[display] ready" 60

VNAMES=()
k=0
for line in "${VLINES[@]}"; do
  read -r -a va <<<"$line"
  name="${va[0]}"
  host="veh$((k % VEH_HOSTS + 1))"
  start "$name" "$host" "$PY" -m clients.programs.cli vehicle --name "$name" "${CLIENT[@]}" "${va[@]:1}" \
    --wall-duration "$WALL" --rate "$RATE"
  VNAMES+=("$name")
  k=$((k + 1))
done
for name in "${VNAMES[@]}"; do wait_log "$name" "[$name] ready" 60; done
say "all ${N_VEH} vehicles ready (${SECONDS}s after start); running ${WALL} s"

# who is connected to the router: one TCP connection per client process, from its host's address
ip netns exec "$(ns core)" ss -tnH state established "( sport = :$PORT )" >"$RESULTS/connections.txt" 2>&1 || true
: >"$RESULTS/procs.tsv"
for name in "${ORDER[@]}"; do
  printf '%s\t%s\t%s\t%s\t%s\n' "$name" "${HOST_OF[$name]}" "$(ns "${HOST_OF[$name]}")" "${PID[$name]}" \
    "$(readlink "/proc/${PID[$name]}/ns/net" 2>/dev/null || echo gone)" >>"$RESULTS/procs.tsv"
done
readlink /proc/$$/ns/net >"$RESULTS/caller-netns.txt"

deadline=$((SECONDS + ${WALL%.*} + 60))
while ((SECONDS < deadline)) && ((INTERRUPTED == 0)); do
  any=0
  for name in "${VNAMES[@]}"; do alive "${PID[$name]}" && any=1; done
  ((any)) || break
  sleep 0.1
done
((SECONDS < deadline)) || say "vehicles still running past the deadline: stopping them"
for name in "${VNAMES[@]}"; do
  if alive "${PID[$name]}"; then finish "$name" 20 INT; else finish "$name" 20; fi
done
for name in monitor display; do finish "$name" 40; done   # they exit once every vehicle is done
finish server 20 INT

# summary: the monitor's, plus exit codes, hosts, addresses, namespaces and connections
codes=""
for name in "${ORDER[@]}"; do codes+="$name=${RC[$name]} "; done
hosts=""
for name in "${ORDER[@]}"; do hosts+="$name=${HOST_OF[$name]} "; done
addrs=""
for h in "${HOSTS[@]}"; do addrs+="$h=$(addr "$h") "; done
"$PY" - "$RESULTS" "$ID" "$CORE_EP" "$codes" "$hosts" "$addrs" "$((SECONDS - T0))" "$INTERRUPTED" <<'EOF'
import json, sys
from pathlib import Path
from clients.programs.demo import final_table
res, rid, ep, codes, hosts, addrs, wall, interrupted = sys.argv[1:]
res = Path(res)
kv = lambda s: dict(x.split("=", 1) for x in s.split())
out = json.loads((res / "monitor.json").read_text()) if (res / "monitor.json").exists() else {}
addr = kv(addrs)
host_of_ip = {v: k for k, v in addr.items()}
conns = []
for line in (res / "connections.txt").read_text().splitlines() if (res / "connections.txt").exists() else []:
    f = line.split()
    if len(f) >= 4 and ":" in f[-1]:
        ip = f[-1].rsplit(":", 1)[0]
        conns.append({"peer": f[-1], "host": host_of_ip.get(ip, "?")})
procs = {}
for line in (res / "procs.tsv").read_text().splitlines():
    name, host, ns, pid, netns = line.split("\t")
    procs[name] = {"host": host, "namespace": ns, "pid": int(pid), "netns": netns}
out.update(run_id=rid, endpoint=ep, addresses=addr, exit_codes={k: int(v) for k, v in kv(codes).items()},
           hosts=kv(hosts), processes=procs, router_connections=conns, recording=str(res / "recording.rrd"),
           caller_netns=(res / "caller-netns.txt").read_text().strip(),
           wall_s=int(wall), interrupted=bool(int(interrupted)))
(res / "summary.json").write_text(json.dumps(out, indent=2))
print(final_table(out))
per_host = {}
for c in conns:
    per_host[c["host"]] = per_host.get(c["host"], 0) + 1
print(f"[netns] router connections per host: {per_host}")
EOF
bad=""
for name in "${ORDER[@]}"; do [[ "${RC[$name]}" == 0 ]] || bad+="$name=${RC[$name]} "; done
say "summary: $RESULTS/summary.json   recording: $RESULTS/recording.rrd   logs: $LOGS"
if [[ -n "$bad" ]]; then
  echo "[netns] processes that did not exit 0: $bad(see their logs)" >&2
  exit 1
fi
((INTERRUPTED == 0)) || exit 130
say "every process exited 0 ($((SECONDS - T0)) s)"
exit 0

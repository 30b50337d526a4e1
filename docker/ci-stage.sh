#!/usr/bin/env bash
# CI's docker stage: build the offline image, run the default compose mission and the
# container-fault scenarios (an agent, then the ground station, killed and started again),
# check the summaries and the agreement with the local launcher, and leave no container,
# network or volume behind.
# Without a reachable Docker engine it says so and exits 0.
set -euo pipefail
cd "$(dirname "$0")/.."
if ! command -v docker >/dev/null; then
    echo "docker stage: skipped (no docker client installed)"; exit 0
fi
if ! reason="$(docker info 2>&1 >/dev/null)"; then
    echo "docker stage: skipped (no reachable Docker engine: ${reason##*$'\n'})"; exit 0
fi
if ! docker compose version >/dev/null 2>&1 && ! command -v docker-compose >/dev/null; then
    echo "docker stage: skipped (an engine but no compose tool: neither \`docker compose\` nor docker-compose)"; exit 0
fi
PROJECT="pacekeeper-ci-$$"
# the live view's host port: a free one, not Foxglove's 8765, which a CI host may have in use
PACEKEEPER_LIVE_PORT="$(python3 -c 'from pacekeeper.deploy.launcher import free_port; print(free_port())')"
export PACEKEEPER_LIVE_PORT
PK=(python3 -m pacekeeper.cli)  # the installed project, whether or not its script is on PATH
# compose runs on the lockstep clock, as the local launcher does: a busy CI machine slows it and
# never changes it (in realtime at speed-up 1 it skipped 140 of 4,001 ticks and was rightly DEGRADED)
COMPOSE=("${PK[@]}" compose-run -f docker-compose.yml -p "$PROJECT" --timeout 600 --quiet)
leftovers() {
    docker ps -aq --filter "label=com.docker.compose.project=$PROJECT"
    docker network ls -q --filter "label=com.docker.compose.project=$PROJECT"
    docker volume ls -q --filter "label=com.docker.compose.project=$PROJECT"
}
cleanup() {
    if [ -n "$(leftovers)" ]; then
        docker-compose -f docker-compose.yml -p "$PROJECT" down -v --remove-orphans -t 5 >/dev/null 2>&1 || true
    fi
}
trap cleanup EXIT
# a failed check shows what CI's log needs to explain it: the fleet's events, the scheduling
# record and every warning the processes logged
check() {
    local run="$1"; shift
    if ! "${PK[@]}" verify "$run" "$@"; then
        python3 -c 'import json,sys; s=json.load(open(sys.argv[1])); [print(k, json.dumps(s.get(k))) for k in ("fleet_events", "scheduling", "safe_state", "conflicts")]' "$run/summary.json" || true
        grep -h "WARNING\|ERROR" "$run"/logs/*.log | head -60 || true
        exit 1
    fi
}
start=$SECONDS
echo "== docker stage: the generated compose file is the committed one"
"${PK[@]}" compose configs/paper-7.2-collision-avoidance.yaml -o - | diff -u docker-compose.yml -
echo "== docker stage: image (debootstrap base, wheelhouse, offline build)"
docker/build-image.sh pacekeeper:latest
echo "== docker stage: the same mission and seed with the local launcher, for comparison"
"${PK[@]}" run configs/paper-7.2-collision-avoidance.yaml --out runs/ci-local --quiet >/dev/null
echo "== docker stage: compose, no fault"
"${COMPOSE[@]}"
rm -rf runs/ci-compose && cp -r runs/compose runs/ci-compose
check runs/ci-compose --strict --like runs/ci-local
echo "== docker stage: compose, agent-robot3 killed at 20 s and started again at 30 s"
"${COMPOSE[@]}" --fault kill:robot3@20:restart@30
rm -rf runs/ci-compose-kill && cp -r runs/compose runs/ci-compose-kill
# its rover stood still while its agent was down: the agent takes up gamma from where the rover
# is and the lag closes at most gamma_dot_max per second, so the coordination bounds are loose
# (the largest error is the lag at the rejoin: 10 s down plus the container's start-up, the
# fleet flying on meanwhile, times the fleet's pace; 12.2-14.2 s measured on 2 cores); safety and
# completeness on the vehicles' true states are what this run must show
check runs/ci-compose-kill --max-coordination-error 25 --max-final-coordination-error 10 \
    --max-tracking-error 5 --rejoined robot3
echo "== docker stage: compose, the ground station killed at 25 s (inside the avoidance), started again at 28 s"
"${COMPOSE[@]}" --fault kill:ground_station@25:restart@28
rm -rf runs/ci-compose-gs && cp -r runs/compose runs/ci-compose-gs
# the protected vehicles hold by the ground-station-loss rule while it is gone (4.03 s of
# coordination error, measured with the local launcher and in compose); the restarted container
# (its command's --incarnation auto) takes the mission up at the restart's exact tick
check runs/ci-compose-gs --strict --max-coordination-error 5 --max-final-coordination-error 0.01
python3 - <<'PY'
import json
s = json.load(open("runs/ci-compose-gs/summary.json"))
runs = s["ground_station"]["incarnations"]
assert [r["incarnation"] for r in runs] == [0, 1] and runs[1]["first_tick"] == 1400, runs
events = [(e["event"], e["who"]) for e in s["fleet_events"]]
assert ("resumed", "ground_station") in events, events
print("ground station restarted in its container: incarnations", [(r["first_tick"], r["last_tick"]) for r in runs])
PY
echo "== docker stage: compose, LOSS=0.3 DELAY_MS=100 JITTER_MS=20 from the environment"
LOSS=0.3 DELAY_MS=100 JITTER_MS=20 "${COMPOSE[@]}"
rm -rf runs/ci-compose-lossy && cp -r runs/compose runs/ci-compose-lossy
check runs/ci-compose-lossy --strict --dropped 0.25:0.35
echo "== docker stage: compose, agents on wrong clocks (robot1 +0.5 s, robot2 -0.3 s, robot3 200 ppm)"
# each agent container reads a clock off or drifting and must find the ground station's over the
# link; its own compose file, beside the mission that declares the faults
mkdir -p runs/ci-clock-src
python3 - <<'PY'
import yaml
m = yaml.safe_load(open("configs/paper-7.2-collision-avoidance.yaml"))
m["rate_hz"] = 25  # 40 ms ticks: a stall of a container host is fewer ticks lost (see below)
m["process_faults"] = [{"action": "clock", "target": "robot1", "offset_s": 0.5},
                       {"action": "clock", "target": "robot2", "offset_s": -0.3},
                       {"action": "clock", "target": "robot3", "drift_ppm": 200}]
yaml.safe_dump(m, open("runs/ci-clock-src/mission.yaml", "w"), sort_keys=False)
PY
"${PK[@]}" compose runs/ci-clock-src/mission.yaml -o runs/ci-clock-src/docker-compose.yml --force
# a clock fault makes the deployment realtime (lockstep reads no host clock): at speed-up 1 and
# 25 Hz, which a 2-core CI machine keeps. Real time it did not keep is said, not hidden: one tick
# a process fell behind makes the run DEGRADED (exit 6; in one run at 50 Hz on 2 cores the ground
# station skipped 75 of 4,001 ticks, stalls up to 0.15 s), which says nothing about the clocks;
# that, and only that, is tried once more
clock_run() { "${PK[@]}" compose-run -f runs/ci-clock-src/docker-compose.yml -p "$PROJECT" --speedup 1 --timeout 600 --quiet; }
code=0
clock_run || code=$?
if [ "$code" = 6 ]; then
    echo "== docker stage: the clock scenario was DEGRADED (this host did not keep real time): once more"
    clock_run
elif [ "$code" != 0 ]; then
    exit "$code"
fi
rm -rf runs/ci-compose-clock && cp -r runs/ci-clock-src/runs/compose runs/ci-compose-clock
check runs/ci-compose-clock --strict --max-clock-error 0.005
left="$(leftovers)"
if [ -n "$left" ]; then
    echo "docker stage: FAILED, left behind: $left"; exit 1
fi
echo "== docker stage: passed in $((SECONDS - start)) s, nothing left running"

"""``pacekeeper verify RUN_DIR``: the checks a deployment's run must pass, on its summary.

Used by CI on the compose runs, and by anyone who wants to know whether a run (of any runner)
is acceptable: collision-free, coordinated within a bound, and (``--like``) within stated
tolerances of another run of the same mission and seed, such as the local launcher's.
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path


@dataclass(frozen=True)
class Tolerances:
    """How far two runs of the same mission may differ and still agree. Each runner's processes
    are scheduled by a different OS (containers, loopback processes), so ticks land a few ms
    apart and the obstacle is sensed at slightly different instants: these bounds are about 3x
    the spread seen between repeated runs of one runner (docs/deploy.md)."""

    min_obstacle_distance_m: float = 0.05
    max_coordination_error_s: float = 0.05
    final_coordination_error_s: float = 0.01
    final_pace: float = 0.01


class VerifyError(RuntimeError):
    """The run directory has no readable summary."""


def read_summary(run_dir: str | Path) -> dict:
    path = Path(run_dir) / "summary.json"
    try:
        return json.loads(path.read_text(encoding="utf-8"))
    except FileNotFoundError:
        raise VerifyError(f"{path}: no summary (did the run finish?)") from None
    except (OSError, ValueError) as exc:
        raise VerifyError(f"{path}: unreadable summary ({exc})") from None


EXIT_OK, EXIT_FAILED_PROCESS, EXIT_UNSAFE, EXIT_INCOMPLETE, EXIT_OFF_PLAN, EXIT_DEGRADED = 0, 1, 3, 4, 5, 6
EXIT_BAD_INPUT = 2  # a bad mission file, option or run directory
EXIT_NOT_STARTED = 7  # the run could not start: an autopilot that never answered, refused arming, a link down
EXIT_INTERRUPTED = 130  # Ctrl-C, as a shell reports SIGINT
# A realtime process that fell behind did not run the law as designed on those ticks: an agent
# more than two ticks behind its schedule holds its vehicles (its watchdog), a ground station more
# than GS_BEHIND_MAX_TICKS behind skips to now, a process behind by more than a freeze skips its
# lost ticks. One such tick makes the run a test of the machine, not of the law (a share of 1 %
# let a run that lost 40 ticks exit 0).
DEGRADED_SKIPPED_SHARE = 0.0
DEFAULT_MAX_TRACKING_ERROR_M = 1.0
# A vehicle whose mean distance from its plan is above this never flew the mission (a copter
# left on the ground, a rover that never moved): the run did not do what it says, whatever the
# distances. The mean, not the max: a vehicle whose agent was killed lags for a while legitimately.
OFF_PLAN_MEAN_M = 1.0


def off_plan(summary: dict) -> list[str]:
    """The vehicles that did not follow their plan, with their mean tracking error."""
    return [f"{vid} (mean {te['mean']:.2f} m from p_i(gamma_i))"
            for vid, te in (summary.get("tracking_error_m") or {}).items()
            if te is not None and te.get("mean") is not None and te["mean"] > OFF_PLAN_MEAN_M]


def unsafe_reasons(summary: dict) -> list[str]:
    """Where the vehicles' true states came closer than d_safe (empty: nowhere)."""
    d_safe = summary.get("d_safe_m")
    out = [f"{vid} came {d:.3f} m from the obstacle" for vid, d in (summary.get("min_obstacle_distance_m") or {}).items()
           if d is not None and d_safe is not None and d < d_safe]
    sep = summary.get("min_separation_m")
    if sep is not None and d_safe is not None and sep < d_safe:
        out.append(f"{' and '.join(summary.get('min_separation_pair') or ['two vehicles'])} came {sep:.3f} m apart")
    return out


def incomplete_reasons(summary: dict) -> list[str]:
    """What the record misses: ticks of a vehicle's or the obstacle's truth, process records."""
    record = summary.get("record") or {}
    silent = record.get("silent_from_s") or {}
    out = [f"{n} ticks of {who}" + (f" (nothing from it after t = {silent[who]:.1f} s)" if who in silent else "")
           for who, n in (record.get("missing_ticks") or {}).items()]
    if record and not record.get("complete") and not out:
        out.append("the truth record")
    if summary.get("incomplete_records"):
        out.append("records of " + ", ".join(summary["incomplete_records"]))
    if not record:
        out.append("the truth record (the summary has none)")
    return out


def _fault_targets(summary: dict) -> set[str]:
    """The processes the run's own process and container faults hit (a clock fault hits no
    process's timing: it is not among them)."""
    out = set()
    for f in (summary.get("process_faults") or []) + (summary.get("container_faults") or []):
        t = str(f.get("target") or "")
        if t and f.get("action") != "clock":
            out |= {t, t.removeprefix("agent-"), t.replace("ground-station", "ground_station")}
    return out


def _explained(who: str, targets: set[str]) -> bool:
    """Whether a fault of the run hit ``who``: a merge label (``agent robot1,robot2 (incarnation
    1)``, ``ground_station``) or a lockstep member (``agent-robot1``, ``vehicle-robot1``). A
    packed process's own name (``robot1-to-robot9-x9``) is matched by its first and last ids."""
    name = who.split(" (")[0]
    if name.startswith("agent "):
        ids = name[len("agent "):].split(",")
    elif name.startswith(("agent-", "vehicle-")):
        rest = name.split("-", 1)[1]
        ids = rest.rsplit("-x", 1)[0].split("-to-") if "-to-" in rest else [rest]
    else:
        ids = [name]
    return name in targets or any(i in targets for i in ids)


def degraded_reasons(summary: dict) -> list[str]:
    """Real time lost that no fault of the run explains: a lockstep participant that missed
    ticks, a realtime process that skipped ticks to keep up, fell behind or froze (empty: none).
    A fault explains only what the process it hit lost: a killed robot2 does not excuse robot1's
    agent falling behind."""
    targets = _fault_targets(summary)
    if summary.get("clock") == "lockstep":
        misses = (summary.get("lockstep") or {}).get("misses") or {}
        return [f"{who} missed {n} ticks of the lockstep clock" for who, n in sorted(misses.items())
                if n and not _explained(who, targets)]
    sched = summary.get("scheduling") or {}
    ticks = int(round((summary.get("duration_s") or 0.0) * (summary.get("rate_hz") or 0.0))) + 1
    out = [f"the {who.replace('_', ' ')} skipped {n:,} of {ticks:,} ticks"
           for who, n in sorted((sched.get("skipped_ticks") or {}).items())
           if ticks and n > DEGRADED_SKIPPED_SHARE * ticks and not _explained(who, targets)]
    freezes = [f for f in sched.get("freezes") or [] if not _explained(str(f.get("who", "")), targets)]
    if freezes:
        out.append(f"processes froze {len(freezes)} times")
    behind = {who: n for who, n in (sched.get("behind_ticks") or {}).items()
              if ticks and n > DEGRADED_SKIPPED_SHARE * ticks and not _explained(who, targets)}
    if behind:
        out.append("falling behind its schedule, " + ", ".join(f"{who} {n:,} ticks" for who, n in sorted(behind.items())))
    return out


def disputed_reasons(summary: dict) -> list[str]:
    """The agents whose word the ground station found not where their vehicles were, and when
    (docs/law.md, disputed states): the fleet flew on their vehicles' measured gamma then."""
    out = []
    for vid, spans in sorted((summary.get("disputes") or {}).items()):
        when = ", ".join(f"{s['from_s']:.1f}-{s['until_s']:.1f} s" if s.get("until_s") is not None
                         else f"from {s['from_s']:.1f} s" for s in spans)
        worst = max((s.get("worst_gap_s") or 0.0 for s in spans), key=abs)
        out.append(f"{vid}'s agent at {when} (its gamma {worst:+.2f} s from its vehicle's at worst)")
    return out


def verdict(summary: dict) -> tuple[int, str]:
    """The exit code of a run and its one-line reason: a run that failed a process, is unsafe
    or whose record is incomplete never exits 0. Disputed agents are named whatever the verdict."""
    code, why = _verdict(summary)
    disputed = disputed_reasons(summary)
    if disputed:
        why += "; DISPUTED: " + "; ".join(disputed) + ": the fleet flew on the measured gamma"
    return code, why


def _verdict(summary: dict) -> tuple[int, str]:
    d_safe = summary.get("d_safe_m")
    missing = incomplete_reasons(summary)
    unsafe = unsafe_reasons(summary)
    if summary.get("interrupted"):
        flown = (f"before that, UNSAFE: {'; '.join(unsafe)} (d_safe {d_safe:g} m)" if unsafe else
                 f"nobody came inside d_safe ({d_safe:g} m) up to then")
        return EXIT_INTERRUPTED, (f"INTERRUPTED at t = {summary.get('t_reached_s', 0.0):.1f} s of "
                                  f"{summary.get('duration_s', 0.0):g} s: a partial verdict; {flown}")
    if summary.get("failed_processes"):
        return EXIT_FAILED_PROCESS, "FAILED: processes exited with an error: " + ", ".join(summary["failed_processes"])
    if unsafe:
        return EXIT_UNSAFE, f"UNSAFE: {'; '.join(unsafe)} (d_safe {d_safe:g} m)"
    if missing:
        return EXIT_INCOMPLETE, "INCOMPLETE: the record misses " + "; ".join(missing) + ": safety cannot be shown"
    if not summary.get("collision_free"):
        return EXIT_UNSAFE, "UNSAFE: the summary says not collision-free"
    degraded = degraded_reasons(summary)
    if degraded:
        return EXIT_DEGRADED, ("DEGRADED: " + "; ".join(degraded) + "; this run is not a test of the law "
                               "(the machine did not keep real time: --clock lockstep runs simulated vehicles on any machine)")
    stray = off_plan(summary)
    if stray:
        return EXIT_OFF_PLAN, "OFF PLAN: the vehicles did not fly the mission: " + ", ".join(stray)
    return EXIT_OK, (f"ok: collision-free on the vehicles' true states (min distance >= d_safe {d_safe:g} m), "
                     f"record complete, every vehicle within {OFF_PLAN_MEAN_M:g} m of its plan on the mean")


def _m(x) -> str:
    return "n/a" if x is None else f"{x:.3f} m"


def _distances(summary: dict) -> str:
    """The closest distances, as a person reads them: ``robot1 0.303 m, robot2 1.8 m; separation
    2.598 m (d_safe 0.4 m)``."""
    ob = summary.get("min_obstacle_distance_m") or {}
    to_obstacle = ", ".join(f"{vid} {_m(d)}" for vid, d in ob.items())
    return ((f"closest to the obstacle {to_obstacle}; " if ob else "")
            + f"separation {_m(summary.get('min_separation_m'))} (d_safe {summary.get('d_safe_m')} m)")


def check_run(summary: dict, *, max_coordination_error_s: float | None, final_coordination_error_s: float | None = 0.01,
              rejoined: tuple[str, ...] = (), dropped: tuple[float, float] | None = None,
              max_tracking_error_m: float | None = DEFAULT_MAX_TRACKING_ERROR_M) -> list[str]:
    """What is wrong with one run (empty: nothing). ``dropped``: the range the fraction of
    received messages dropped by the fault model must fall in (the link faults took effect).
    A bound given as None is not checked (``verify`` with no options: the run's verdict alone)."""
    problems = []
    if summary.get("interrupted"):
        problems.append(f"the run was interrupted at t = {summary.get('t_reached_s', 0.0):.1f} s of "
                        f"{summary.get('duration_s')} s: its verdict is partial")
    if dropped is not None:
        m = summary.get("messages") or {}
        fraction = m.get("dropped", 0) / m["received"] if m.get("received") else None
        if fraction is None or not dropped[0] <= fraction <= dropped[1]:
            problems.append(f"fraction of messages dropped by the link faults {fraction} outside {list(dropped)}")
    if not summary.get("collision_free"):
        problems.append("not collision-free: " + _distances(summary))
    err = summary.get("max_coordination_error_s")
    if max_coordination_error_s is not None and (err is None or (err > max_coordination_error_s and not freezes(summary))):
        problems.append(f"max coordination error {err} s above {max_coordination_error_s} s")
    final = summary.get("final_coordination_error_s")
    if final_coordination_error_s is not None:
        allowed = max(final_coordination_error_s, freeze_residual_s(summary))
        if final is None or final > allowed:
            problems.append(f"final coordination error {final} s above {allowed:g} s")
    if summary.get("bound_violations"):
        problems.append(f"{summary['bound_violations']} feasibility-bound violations")
    missing = incomplete_reasons(summary)
    if missing:
        problems.append("record incomplete: misses " + "; ".join(missing))
    for vid, te in (summary.get("tracking_error_m") or {}).items() if max_tracking_error_m is not None else ():
        if te is None or te["max"] > max_tracking_error_m:
            problems.append(f"{vid}: tracking error {te and round(te['max'], 3)} m above {max_tracking_error_m} m "
                            "(the vehicle did not follow its plan)")
    if summary.get("failed_processes"):
        problems.append(f"failed processes {summary['failed_processes']}")
    ticks = summary.get("ticks_recorded") or {}
    for vid in rejoined:
        incarnations = [p for p in (summary.get("processes") or []) if vid in (p.get("ids") or [])]
        back = [p for p in incarnations if (p.get("rejoined_at_s") or {}).get(vid) is not None]
        if not back:
            problems.append(f"{vid} did not rejoin (processes: {incarnations})")
        if not ticks.get(vid):
            problems.append(f"{vid} recorded no tick")
    return problems


def freezes(summary: dict) -> list[dict]:
    """The stalls the record shows (a process woke too late to make its ticks up)."""
    return list((summary.get("scheduling") or {}).get("freezes") or [])


def freeze_residual_s(summary: dict) -> float:
    """The coordination error a recorded freeze may still leave at the end: the time it lost, less
    what the lag can have closed since at ``gamma_dot_max`` (eq. 5's fastest catch-up)."""
    sched = summary.get("scheduling") or {}
    rate, end = sched.get("gamma_dot_max"), summary.get("duration_s")
    if not freezes(summary) or not rate or end is None:
        return 0.0
    return max(0.0, max(f["behind_s"] - rate * (end - f["t_s"]) for f in freezes(summary)))


def freeze_note(summary: dict, max_coordination_error_s: float) -> str | None:
    """Why the bound on the largest coordination error was not applied, if it was not: a frozen
    process comes back behind and closes the lag at the rate the bounds allow, whatever the law
    does; safety, completeness and the final error are still checked."""
    err = summary.get("max_coordination_error_s")
    found = freezes(summary)
    if err is None or err <= max_coordination_error_s or not found:
        return None
    what = ", ".join(f"{f['who']} lost {f['behind_s']:.2f} s at {f['t_s']:.1f} s" for f in found)
    return (f"max coordination error {err:.4f} s above {max_coordination_error_s} s follows recorded freezes "
            f"({what}): that bound is not applied; safety, the record and the final error are")


def compare(a: dict, b: dict, tol: Tolerances = Tolerances()) -> list[str]:
    """Where run ``a`` and run ``b`` (same mission, same seed) disagree beyond ``tol``."""
    problems = []
    for key in ("mission", "seed", "avoidance"):
        if a.get(key) != b.get(key):
            problems.append(f"different {key}: {a.get(key)!r} vs {b.get(key)!r}")
    for vid, da in (a.get("min_obstacle_distance_m") or {}).items():
        db = (b.get("min_obstacle_distance_m") or {}).get(vid)
        if da is None or db is None or abs(da - db) > tol.min_obstacle_distance_m:
            problems.append(f"{vid}: closest to the obstacle {da} m vs {db} m (tolerance {tol.min_obstacle_distance_m} m)")
    # after a freeze (the scheduler's), the coordination figures say how the fleet recovered, not
    # whether the two runners agree: only the distances are compared then
    keys = [] if (freezes(a) or freezes(b)) else [("max_coordination_error_s", tol.max_coordination_error_s),
                                                  ("final_coordination_error_s", tol.final_coordination_error_s),
                                                  ("final_pace", tol.final_pace)]
    for key, bound in keys:
        x, y = a.get(key), b.get(key)
        if x is None or y is None or abs(x - y) > bound:
            problems.append(f"{key}: {x} vs {y} (tolerance {bound})")
    return problems


def clock_problems(summary: dict, max_clock_error_s: float) -> list[str]:
    """Every agent process with an injected clock fault estimated its offset within
    ``max_clock_error_s`` of the one the fault made, and none flew stale for an uncertain clock."""
    clocks = summary.get("clocks") or {}
    faulted = {w: c for w, c in clocks.items() if "injected_offset_s" in c}
    if not faulted:
        return ["no clock fault was injected (or no agent recorded its clock)"]
    out = []
    for who, c in faulted.items():
        if c.get("offset_s") is None:
            out.append(f"{who} ({c['fault']}): no offset estimated")
            continue
        err = c["offset_s"] - c["injected_offset_s"]
        if abs(err) > max_clock_error_s:
            out.append(f"{who} ({c['fault']}): offset {c['offset_s']:+.4f} s, the fault made {c['injected_offset_s']:+.4f} s "
                       f"({1e3 * err:+.1f} ms, limit {1e3 * max_clock_error_s:g} ms)")
    for who, c in clocks.items():
        if c.get("stale_ticks"):
            out.append(f"{who}: {c['stale_ticks']} ticks held for an uncertain clock")
    return out


# ``verify --strict``: the bounds a fault-free run of the paper missions keeps
STRICT = {"max_coordination_error_s": 0.1, "final_coordination_error_s": 0.01,
          "max_tracking_error_m": DEFAULT_MAX_TRACKING_ERROR_M}


def applied_checks(*, max_coordination_error_s=None, final_coordination_error_s=None, max_tracking_error_m=None,
                   like=None, dropped=None, rejoined=(), max_clock_error_s=None) -> list[str]:
    """The stricter checks ``verify`` applies beyond the run's own verdict, each with whether it
    judges the max or the mean, in words."""
    out = []
    if max_coordination_error_s is not None:
        out.append(f"coordination error (the max after 1 s) <= {max_coordination_error_s:g} s")
    if final_coordination_error_s is not None:
        out.append(f"final coordination error <= {final_coordination_error_s:g} s")
    if max_tracking_error_m is not None:
        out.append(f"tracking error (the max of each vehicle) <= {max_tracking_error_m:g} m")
    if dropped is not None:
        out.append(f"dropped fraction in [{dropped[0]:g}, {dropped[1]:g}]")
    out += [f"{vid} rejoined" for vid in rejoined]
    if max_clock_error_s is not None:
        out.append(f"clock offsets within {1e3 * max_clock_error_s:g} ms")
    if like is not None:
        out.append(f"agrees with {like}")
    return out


def verify(run_dir: str | Path, *, like: str | Path | None = None, max_coordination_error_s: float | None = None,
           rejoined: tuple[str, ...] = (), dropped: tuple[float, float] | None = None,
           max_tracking_error_m: float | None = None,
           final_coordination_error_s: float | None = None, max_clock_error_s: float | None = None) -> tuple[dict, list[str]]:
    """The run's summary and what its stricter checks find; every bound None by default (the
    run's own verdict alone), ``STRICT`` the usual ones."""
    summary = read_summary(run_dir)
    messages = Path(run_dir) / "messages.json"
    if rejoined and messages.exists():
        summary = {**summary, "processes": json.loads(messages.read_text()).get("processes")}
    problems = check_run(summary, max_coordination_error_s=max_coordination_error_s, rejoined=rejoined,
                         dropped=dropped, max_tracking_error_m=max_tracking_error_m,
                         final_coordination_error_s=final_coordination_error_s)
    if max_clock_error_s is not None:
        problems += clock_problems(summary, max_clock_error_s)
    if like is not None:
        problems += [f"vs {like}: {p}" for p in compare(summary, read_summary(like))]
    return summary, problems

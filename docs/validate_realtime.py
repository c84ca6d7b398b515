#!/usr/bin/env python3
"""The network model against real processes (docs/realtime.md, "Model and
real runs").

For each point (latency L, loss p) of the grid: the in-process model
(`formation sim` with a [network] section) over MODEL_SEEDS seeds, and
RT_RUNS real-time distributed runs (`formation launch --clock realtime`,
the same [network] injected on the real links, network seeds 1..RT_RUNS).
Both use L and p on every link the runtime has; the neighbour hop, which the
runtime does not have (neighbour states come in the plant's batch), is free
in the model too. Writes validation.csv and prints a Markdown table.

    python3 docs/validate_realtime.py target/release/formation \\
        scenarios/paper-example2.toml results/validation [RT_RUNS] [MODEL_SEEDS]
"""

import csv
import json
import os
import subprocess
import sys

POINTS = [(0.0, 0.0), (0.001, 0.0), (0.002, 0.0), (0.0, 0.05), (0.001, 0.05), (0.0, 0.2), (0.001, 0.2)]
HOLD = 0.1  # m: max ADE after the transient at which a run "holds" (as formation sweep)


def scenario(base: str, latency: float, loss: float, seed: int) -> str:
    return (
        base
        + f"\n[network]\nlatency = {latency!r}\nloss = {loss!r}\nseed = {seed}\n"
        + "\n[network.links.neighbor_state]\nlatency = 0.0\nloss = 0.0\n"
    )


def matched(base: str, loop: int, broadcast: int, period: float, loss: float, seed: int) -> str:
    """The model with the real runs' measured delays, in whole periods: a
    state used at once, its control taking effect `loop` periods after the
    state was sampled, the broadcast `broadcast` periods old; the same loss
    on states and controls."""
    return (
        base
        + f"\n[network]\nlatency = 0.0\nloss = {loss!r}\nseed = {seed}\n"
        + "\n[network.links.neighbor_state]\nloss = 0.0\n"
        + f"\n[network.links.agent_control]\nlatency = {loop * period!r}\n"
        + f"\n[network.links.leader_broadcast]\nlatency = {broadcast * period!r}\nloss = 0.0\n"
    )


def run_once(cmd, d):
    """Runs `cmd` writing into `d`, unless `d` already holds its summary (a rerun reuses it)."""
    if not os.path.exists(os.path.join(d, "summary.json")):
        subprocess.run(cmd, capture_output=True)


def summary(d: str) -> dict:
    with open(os.path.join(d, "summary.json")) as f:
        return json.load(f)


def outcome(s: dict) -> dict:
    m = s["metrics"]
    bounded = s.get("failure") is None or "not held" in (s.get("failure") or "")
    bounded = bounded and m.get("all_finite", True) and m["steps"] > 0 and m.get("max_ade_after_transient") is not None
    r = s.get("realtime") or {}
    return {
        "bounded": bool(bounded),
        "mean_ade": m.get("mean_ade_after_transient") if bounded else None,
        "max_ade": m.get("max_ade_after_transient") if bounded else None,
        "loop": (r.get("loop_periods") or {}).get("mean"),
        "age_states": ((r.get("input_age") or {}).get("states") or {}).get("p50"),
        "age_control": ((r.get("input_age") or {}).get("control") or {}).get("p50"),
        "late_p99": (r.get("tick_lateness") or {}).get("p99"),
        "held_schedule": r.get("schedule_held"),
        "age_broadcast": ((r.get("input_age") or {}).get("broadcast") or {}).get("p50"),
        "loop_p50": (r.get("loop_periods") or {}).get("p50"),
        "failure": s.get("failure"),
    }


def spread(values):
    v = [x for x in values if x is not None]
    return (min(v), max(v)) if v else (None, None)


def fmt(x, spec=".2e"):
    return "–" if x is None else format(x, spec)


def main() -> None:
    exe, scen, out = sys.argv[1], sys.argv[2], sys.argv[3]
    rt_runs = int(sys.argv[4]) if len(sys.argv) > 4 else 3
    seeds = int(sys.argv[5]) if len(sys.argv) > 5 else 20
    os.makedirs(out, exist_ok=True)
    base = open(scen).read()
    rows = []
    for latency, loss in POINTS:
        tag = f"L{latency * 1e3:g}ms-p{loss * 100:g}"
        model, real = [], []
        for seed in range(1, seeds + 1):
            path = os.path.join(out, f"{tag}-s{seed}.toml")
            open(path, "w").write(scenario(base, latency, loss, seed))
            d = os.path.join(out, f"model-{tag}-s{seed}")
            run_once([exe, "sim", path, "--out", d, "--no-plot"], d)
            model.append(outcome(summary(d)))
            if seed <= rt_runs:
                d = os.path.join(out, f"real-{tag}-s{seed}")
                run_once([exe, "launch", path, "--out", d, "--clock", "realtime", "--no-plot"], d)
                real.append(outcome(summary(d)))
        # Real runs whose plant did not keep the period are not real-time runs: set apart.
        off_schedule = [r for r in real if r["held_schedule"] is False]
        real = [r for r in real if r["held_schedule"] is not False]
        period = summary(d)["control_period"]
        loops = sorted(r["loop_p50"] for r in real if r["loop_p50"] is not None)
        ages_b = sorted(r["age_broadcast"] for r in real if r["age_broadcast"] is not None)
        twin = []
        if loops and ages_b:
            loop = int(round(loops[len(loops) // 2]))
            broadcast = max(1, int(-(-ages_b[len(ages_b) // 2] // period)))
            for seed in range(1, seeds + 1):
                path = os.path.join(out, f"{tag}-matched-s{seed}.toml")
                open(path, "w").write(matched(base, loop, broadcast, period, loss, seed))
                d = os.path.join(out, f"matched-{tag}-s{seed}")
                run_once([exe, "sim", path, "--out", d, "--no-plot"], d)
                twin.append(outcome(summary(d)))
        held = lambda runs: sum(1 for r in runs if r["bounded"] and r["max_ade"] <= HOLD)
        t_lo, t_hi = spread(r["mean_ade"] for r in twin)
        m_lo, m_hi = spread(r["mean_ade"] for r in model)
        r_lo, r_hi = spread(r["mean_ade"] for r in real)
        inside = None
        if r_lo is not None and m_lo is not None:
            inside = all(m_lo <= r["mean_ade"] <= m_hi for r in real if r["mean_ade"] is not None)
        mean = lambda xs: (sum(xs) / len(xs)) if xs else None
        row = {
            "latency_s": latency,
            "loss": loss,
            "model_runs": len(model),
            "model_held": held(model),
            "model_mean_ade_min": m_lo,
            "model_mean_ade_max": m_hi,
            "real_runs": len(real),
            "real_held": held(real),
            "real_mean_ade_min": r_lo,
            "real_mean_ade_max": r_hi,
            "real_inside_model_spread": inside,
            "real_off_schedule": len(off_schedule),
            "matched_loop_periods": loop if twin else None,
            "matched_broadcast_periods": broadcast if twin else None,
            "matched_held": held(twin),
            "matched_mean_ade_min": t_lo,
            "matched_mean_ade_max": t_hi,
            "real_inside_matched_spread": (
                all(t_lo <= r["mean_ade"] <= t_hi for r in real if r["mean_ade"] is not None)
                if t_lo is not None and any(r["mean_ade"] is not None for r in real)
                else None
            ),
            "real_loop_periods": mean([r["loop"] for r in real if r["loop"] is not None]),
            "real_state_age_p50_s": mean([r["age_states"] for r in real if r["age_states"] is not None]),
            "real_control_age_p50_s": mean([r["age_control"] for r in real if r["age_control"] is not None]),
            "real_tick_late_p99_s": max([r["late_p99"] for r in real if r["late_p99"] is not None], default=None),
            "real_schedule_held": all(r["held_schedule"] for r in real if r["held_schedule"] is not None),
        }
        rows.append(row)
        print(f"{tag}: model {row['model_held']}/{seeds} held, real {row['real_held']}/{rt_runs} held", file=sys.stderr)
    with open(os.path.join(out, "validation.csv"), "w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=list(rows[0].keys()))
        w.writeheader()
        for r in rows:
            w.writerow({k: ("" if v is None else v) for k, v in r.items()})
    yn = lambda b: "–" if b is None else ("yes" if b else "no")
    print("| latency (ms) | loss (%) | model held | model mean ADE (min–max) | real held | real mean ADE (min–max) | inside | real loop (periods) | real age states / control p50 (ms) | matched model (loop, broadcast) held | matched mean ADE (min–max) | inside |")
    print("| --- | --- | --- | --- | --- | --- | --- | --- | --- | --- | --- | --- |")
    for r in rows:
        print(
            f"| {r['latency_s'] * 1e3:g} | {r['loss'] * 100:g} | {r['model_held']}/{r['model_runs']} "
            f"| {fmt(r['model_mean_ade_min'])}–{fmt(r['model_mean_ade_max'])} | {r['real_held']}/{r['real_runs']} "
            f"| {fmt(r['real_mean_ade_min'])}–{fmt(r['real_mean_ade_max'])} "
            f"| {yn(r['real_inside_model_spread'])} "
            f"| {fmt(r['real_loop_periods'], '.2f')} "
            f"| {fmt(r['real_state_age_p50_s'] and r['real_state_age_p50_s'] * 1e3, '.2f')} / "
            f"{fmt(r['real_control_age_p50_s'] and r['real_control_age_p50_s'] * 1e3, '.2f')} "
            f"| ({r['matched_loop_periods']}, {r['matched_broadcast_periods']}) {r['matched_held']}/{r['model_runs']} "
            f"| {fmt(r['matched_mean_ade_min'])}–{fmt(r['matched_mean_ade_max'])} | {yn(r['real_inside_matched_spread'])} |"
            + (f" ({r['real_off_schedule']} real run(s) off schedule, set apart)" if r["real_off_schedule"] else "")
        )


if __name__ == "__main__":
    main()
